"""The wheel ships every package of the source tree (pyproject lists them explicitly)."""

from __future__ import annotations

import pathlib
import tomllib

ROOT = pathlib.Path(__file__).parent.parent


def test_every_package_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "mjxrl").rglob("__init__.py")}
    missing = found - listed
    assert not missing, (f"add {sorted(missing)} to [tool.setuptools] packages in pyproject.toml "
                         "(else the wheel lacks them)")
    assert "mjxrl.envs" in listed
