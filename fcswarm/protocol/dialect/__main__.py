"""``python -m fcswarm.protocol.dialect``: regenerate ``common_subset.xml`` and ``fcswarm_v20.py``."""

from fcswarm.protocol.dialect import MODULE, generate

generate(MODULE)
print(f"wrote {MODULE}")
