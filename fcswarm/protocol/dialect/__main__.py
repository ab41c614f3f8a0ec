"""``python -m fcswarm.protocol.dialect``: regenerate ``fcswarm_v20.py`` from ``fcswarm.xml``."""

from fcswarm.protocol.dialect import MODULE, generate

generate(MODULE)
print(f"wrote {MODULE}")
