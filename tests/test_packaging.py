"""The packaging layout of pyproject.toml: one folder (src/) holds the whole `shellpga` package, as
links to the top-level folders, so that setuptools installs it in editable mode as a plain .pth
entry (the meta-path finder it uses for any other layout prints a warning on every install), and
every Python package of those folders goes into the wheel."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP_LEVEL = ("core", "api", "service", "cli")


def setuptools_config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_src_holds_the_package_as_links_to_the_top_level_folders():
    config = setuptools_config()
    assert config["package-dir"] == {"": "src"}
    for name in TOP_LEVEL:
        link = ROOT / "src" / "shellpga" / name
        assert link.is_symlink(), f"{link} is not a link"
        assert link.resolve() == (ROOT / name).resolve(), f"{link} -> {link.resolve()}"
    # `shellpga` is a namespace package: no __init__.py, nothing else in the folder
    assert sorted(p.name for p in (ROOT / "src" / "shellpga").iterdir()) == sorted(TOP_LEVEL)


def test_every_package_is_listed_and_the_layout_is_simple():
    """setuptools' condition for the .pth strategy (`editable_wheel._simple_layout`): every
    listed package is the folder its dotted name names under src/; the top package `shellpga` is
    listed, which anchors that common parent."""
    packages = setuptools_config()["packages"]
    assert "shellpga" in packages
    for package in packages:
        assert (ROOT / "src" / Path(*package.split("."))).is_dir(), package
    found = {
        ".".join(("shellpga", *init.parent.relative_to(ROOT).parts))
        for name in TOP_LEVEL
        for init in (ROOT / name).rglob("__init__.py")
    }
    assert found <= set(packages), f"packages missing from pyproject.toml: {found - set(packages)}"


def test_the_installed_package_is_this_checkout():
    import shellpga.cli
    import shellpga.core

    for module, name in ((shellpga.core, "core"), (shellpga.cli, "cli")):
        assert Path(module.__file__).resolve().parent == (ROOT / name).resolve()
