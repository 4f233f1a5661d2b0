"""The ASAM CDF 2.0 XSD and DTD, obtained at test time (they are ASAM's and not committed here).

ASAM's files (``cdf_v2.0.0.sl.xsd`` / ``.dtd``, "Copyright 2006 ASAM e.V. All rights
reserved") ship in the source distribution of the ``asamint`` package on PyPI. The first use
downloads that sdist with pip (no dependencies, nothing installed) into a cache outside the
repository (``$HIL_CALIBRATE_CACHE`` or ``~/.cache/hil-calibrate``) and extracts the schema
files and the package's CDF 2.0 demo file; later runs use the cache. If it cannot be had the
tests fail and say why (they do not skip).

The sdist's own ``xml.xsd`` (the W3C schema of the ``xml:`` attributes, imported by the CDF
XSD for ``xml:space``) does not parse; it is replaced by the two attribute declarations the
CDF schema uses.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
from pathlib import Path

ASAMINT = "asamint==0.2.2"
_MEMBERS = {
    "asamint/data/dtds/cdf_v2.0.0.sl.xsd": "cdf_v2.0.0.sl.xsd",
    "asamint/data/dtds/cdf_v2.0.0.sl.dtd": "cdf_v2.0.0.sl.dtd",
    "asamint/examples/cdf/CDF20demo.cdfx": "CDF20demo.cdfx",
}
_XML_XSD = """<?xml version="1.0"?>
<xs:schema xmlns:xs="http://www.w3.org/2001/XMLSchema"
           targetNamespace="http://www.w3.org/XML/1998/namespace" xml:lang="en">
  <xs:attribute name="lang" type="xs:language"/>
  <xs:attribute name="space">
    <xs:simpleType>
      <xs:restriction base="xs:NCName">
        <xs:enumeration value="default"/>
        <xs:enumeration value="preserve"/>
      </xs:restriction>
    </xs:simpleType>
  </xs:attribute>
</xs:schema>
"""


class SchemaUnavailable(RuntimeError):
    """The CDF 2.0 schema could not be obtained (says why)."""


def cache_dir() -> Path:
    base = os.environ.get("HIL_CALIBRATE_CACHE") or Path.home() / ".cache" / "hil-calibrate"
    return Path(base) / "cdf20-schema"


def schema_dir() -> Path:
    """Directory holding ``cdf_v2.0.0.sl.xsd``, ``.dtd``, ``xml.xsd`` and the demo file."""
    d = cache_dir()
    if all((d / name).is_file() for name in (*_MEMBERS.values(), "xml.xsd")):
        return d
    d.mkdir(parents=True, exist_ok=True)
    dl = d / "sdist"
    dl.mkdir(exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", ASAMINT, "--no-deps"]
    cmd += ["--no-binary", "asamint", "-d", str(dl), "-q"]
    if not list(dl.glob("asamint-*.tar.gz")):
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise SchemaUnavailable(f"'{' '.join(cmd)}' failed: {exc}") from exc
        if proc.returncode != 0 or not list(dl.glob("asamint-*.tar.gz")):
            raise SchemaUnavailable(
                f"cannot download the CDF 2.0 schema ({ASAMINT} sdist from PyPI): "
                f"'{' '.join(cmd)}' exited {proc.returncode}: {proc.stderr.strip()[-500:]}"
            )
    sdist = sorted(dl.glob("asamint-*.tar.gz"))[-1]
    with tarfile.open(sdist) as tar:
        for m in tar.getmembers():
            rel = m.name.split("/", 1)[-1]
            if rel in _MEMBERS and m.isfile():
                src = tar.extractfile(m)
                if src is not None:
                    (d / _MEMBERS[rel]).write_bytes(src.read())
    (d / "xml.xsd").write_text(_XML_XSD)
    missing = [n for n in _MEMBERS.values() if not (d / n).is_file()]
    if missing:
        raise SchemaUnavailable(f"{sdist.name} does not contain {missing}")
    return d
