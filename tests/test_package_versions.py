"""The versions a summary records are importlib.metadata's, read without parsing every
header: the same string for every installed distribution, the same precedence along
sys.path, and "not installed" where importlib.metadata finds none."""

from __future__ import annotations

import sys
from importlib import metadata

import pytest

from robq_sim.output import table


def _metadata_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def test_package_versions_are_importlib_metadatas() -> None:
    table._package_versions.cache_clear()
    assert table.package_versions() == {p: _metadata_version(p) for p in table.VERSIONED}


def test_the_scan_agrees_with_importlib_metadata_on_every_installed_distribution() -> None:
    names = sorted({d.metadata["Name"] for d in metadata.distributions() if d.metadata["Name"]})
    assert len(names) > 20  # the environment's distributions, not an empty sample
    found = table._scan_versions(names)
    assert len(found) >= 0.9 * len(names)  # plain directories: nearly all of them
    for name in names:
        key = table._dist_key(name)
        if key in found:
            assert found[key] == metadata.version(name), name


def test_the_first_sys_path_entry_wins_and_a_missing_one_is_not_installed(
        tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Tamper: a distribution placed first on sys.path shadows the installed numpy for both
    readers; a name nowhere is "not installed" (through importlib.metadata)."""
    info = tmp_path / "NumPy-99.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: numpy\nVersion: 99.1\n\n"
                                   "Version: 0.0 (the body, not a header)\n")
    monkeypatch.setattr(sys, "path", [str(tmp_path), *sys.path])
    monkeypatch.setattr(table, "VERSIONED", ("numpy", "no-such-distribution-robq"))
    table._package_versions.cache_clear()
    try:
        got = table.package_versions()
        assert got == {"numpy": "99.1", "no-such-distribution-robq": "not installed"}
        assert got["numpy"] == metadata.version("numpy")
    finally:
        table._package_versions.cache_clear()
