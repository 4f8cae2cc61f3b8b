"""Print a pip constraints file pinning each runtime dependency of pyproject.toml to its stated lower
bound (`name>=X` → `name==X`), so that `make check-install` installs the oldest versions the package
claims to support. Dependencies without a lower bound are left to pip. Standard library only (it runs
with the bare python3 of a fresh machine)."""

from __future__ import annotations

import re
import sys
import tomllib

_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)(\[[^\]]*\])?\s*(.*)$")


def lower_bounds(pyproject: str) -> list[str]:
    with open(pyproject, "rb") as fh:
        deps = tomllib.load(fh)["project"]["dependencies"]
    out = []
    for dep in deps:
        m = _REQ.match(dep.split(";")[0])
        if not m:
            raise SystemExit(f"{pyproject}: cannot read the requirement {dep!r}")
        low = re.search(r"(?:>=|==|~=)\s*([0-9][^,\s]*)", m.group(3))
        if low:
            out.append(f"{m.group(1)}=={low.group(1)}")
    return out


if __name__ == "__main__":
    print("\n".join(lower_bounds(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml")))
