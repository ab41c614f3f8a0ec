"""``python -m fcswarm.dialect``: regenerate ``fcswarm_v20.py`` from ``fcswarm.xml``."""

from fcswarm.dialect import MODULE, generate

generate(MODULE)
print(f"wrote {MODULE}")
