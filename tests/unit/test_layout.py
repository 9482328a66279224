"""The tests are in layers: a test file sits in tests/unit/ (mirroring the package it tests),
tests/integration/ or tests/scenarios/, never loose at the top, so the folder's marker applies."""

from __future__ import annotations

from tests.paths import REPO_ROOT

TESTS = REPO_ROOT / "tests"
LAYERS = ("unit", "integration", "scenarios")


def test_every_test_file_is_in_a_layer() -> None:
    loose = [p.name for p in TESTS.glob("test_*.py")]
    assert not loose, f"move these into tests/{{unit/<package>,integration,scenarios}}/: {loose}"
    outside = [
        str(p.relative_to(TESTS)) for p in TESTS.rglob("test_*.py") if p.relative_to(TESTS).parts[0] not in LAYERS
    ]
    assert not outside, outside


def test_the_unit_layer_mirrors_packages_that_exist() -> None:
    for folder in (TESTS / "unit").rglob("*"):
        if folder.is_dir() and folder.name != "__pycache__":
            package = REPO_ROOT / folder.relative_to(TESTS / "unit")
            assert package.is_dir(), f"tests/unit/{folder.relative_to(TESTS / 'unit')} mirrors no package"


def test_every_test_folder_is_a_package() -> None:
    """Without __init__.py, two test files of one name in different folders collide."""
    for folder in TESTS.rglob("*"):
        if folder.is_dir() and folder.name != "__pycache__" and any(folder.glob("test_*.py")):
            assert (folder / "__init__.py").exists(), folder
