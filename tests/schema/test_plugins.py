"""The plug-in registry finds built-ins in their folder and third-party plug-ins through entry points (a real
dist-info on sys.path, as `pip install` leaves it), and refuses what would silently change a command."""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from smartpretrain.schema.plugins import PluginError, PluginRegistry


@dataclass(frozen=True)
class Thing:
    name: str


def write_package(root: Path, name: str, files: dict[str, str]) -> None:
    for relative, text in files.items():
        path = root / name / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def write_distribution(root: Path, dist: str, group: str, entries: dict[str, str]) -> None:
    """A dist-info folder with entry_points.txt, what pip writes for `[project.entry-points]`."""
    info = root / f"{dist}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    lines = "".join(f"{name} = {value}\n" for name, value in entries.items())
    (info / "entry_points.txt").write_text(f"[{group}]\n{lines}")


@pytest.fixture
def site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    yield tmp_path
    for name in [m for m in sys.modules if m.split(".")[0] in {"builtins_pkg", "thirdparty"}]:
        del sys.modules[name]


THING = "from test_plugins import Thing\n"


def registry(group: str = "sp.test.things") -> PluginRegistry[Thing]:
    return PluginRegistry("thing", group, "builtins_pkg", "THING", Thing)


def test_builtins_and_entry_points_are_found_and_listed(site: Path) -> None:
    write_package(site, "builtins_pkg", {"__init__.py": "", "helpers/__init__.py": "",
                                          "alpha/__init__.py": THING + "THING = Thing('alpha')\n",
                                          "beta/__init__.py": THING + "THING = Thing('beta')\n"})
    write_package(site, "thirdparty", {"__init__.py": THING + "MINE = Thing('mine')\n"})
    write_distribution(site, "thirdparty", "sp.test.things", {"mine": "thirdparty:MINE"})
    things = registry()
    assert things.names() == ["alpha", "beta", "mine"]  # a sub-package without the attribute is not a plug-in
    assert things.get("mine").name == "mine"
    assert "entry point sp.test.things:mine" in things.origin("mine") and "thirdparty 1.0" in things.origin("mine")
    assert things.origin("alpha") == "built-in builtins_pkg.alpha"
    with pytest.raises(PluginError, match=r"unknown thing 'gamma'; known: alpha, beta, mine"):
        things.get("gamma")


def test_a_builtin_also_declared_as_an_entry_point_is_one_plugin(site: Path) -> None:
    write_package(site, "builtins_pkg", {"__init__.py": "", "alpha/__init__.py": THING + "THING = Thing('alpha')\n"})
    write_distribution(site, "builtins", "sp.test.things", {"alpha": "builtins_pkg.alpha:THING"})
    assert registry().names() == ["alpha"]


def test_two_objects_under_one_name_are_refused_naming_both(site: Path) -> None:
    write_package(site, "builtins_pkg", {"__init__.py": "", "alpha/__init__.py": THING + "THING = Thing('alpha')\n"})
    write_package(site, "thirdparty", {"__init__.py": THING + "FAKE = Thing('alpha')\n"})
    write_distribution(site, "thirdparty", "sp.test.things", {"alpha": "thirdparty:FAKE"})
    with pytest.raises(PluginError, match=r"two thing plug-ins are named 'alpha': built-in builtins_pkg.alpha and "
                                          r"entry point sp.test.things:alpha = thirdparty:FAKE"):
        registry().names()


def test_a_broken_or_wrong_plugin_is_named(site: Path) -> None:
    write_package(site, "builtins_pkg", {"__init__.py": ""})
    write_package(site, "thirdparty", {"__init__.py": "raise ImportError('needs libfoo')\n"})
    write_distribution(site, "thirdparty", "sp.test.broken", {"bad": "thirdparty:X"})
    with pytest.raises(PluginError, match=r"sp.test.broken:bad = thirdparty:X of thirdparty 1.0 failed to load: "
                                          r"ImportError: needs libfoo"):
        registry("sp.test.broken").names()
    broken = registry("sp.test.broken")
    for _ in range(2):  # the second call fails the same way: no partial list that looks whole
        with pytest.raises(PluginError, match="failed to load"):
            broken.names()
    with pytest.raises(PluginError, match="thing plug-in from registered in code is a str, not a Thing"):
        registry().register("not a thing")  # type: ignore[arg-type]
