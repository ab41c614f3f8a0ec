"""fcswarm's MAVLink 2 dialect: ``fcswarm.xml`` (which includes MAVLink's ``common.xml``) and the module
pymavlink's mavgen generates from it, ``fcswarm_v20.py``, committed beside it.

Regenerate after editing the XML with ``python -m fcswarm.protocol.dialect``; a test regenerates it and checks
that the committed module is identical.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

HERE = Path(__file__).parent
XML = HERE / "fcswarm.xml"
MODULE = HERE / "fcswarm_v20.py"


def generate(out: Path) -> None:
    """Run mavgen (Python 3, wire protocol 2.0) on ``fcswarm.xml`` and write the module to ``out``."""
    import pymavlink
    from pymavlink.generator import mavgen

    shipped = Path(pymavlink.__file__).parent / "dialects" / "v20"
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("common.xml", "standard.xml", "minimal.xml"):
            shutil.copy(shipped / name, Path(tmp) / name)
        xml = Path(tmp) / XML.name
        shutil.copy(XML, xml)
        opts = mavgen.Opts(str(out), wire_protocol="2.0", language="Python3", validate=True)
        if not mavgen.mavgen(opts, [str(xml)]):
            raise RuntimeError("mavgen failed on fcswarm.xml")
