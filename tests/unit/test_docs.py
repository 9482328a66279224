"""The docs agree with the code: every key and message type is in common/README.md's tables,
and every relative link between the READMEs points at a file that exists."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest

from common import messages
from common.keys import Keys
from tests.paths import REPO_ROOT

ROOT = REPO_ROOT
COMMON_README = ROOT / "common" / "README.md"
_NOT_OURS = {"build", "dist", "node_modules"}  # a wheel build leaves copies in build/
DOCS = sorted(
    p
    for p in ROOT.rglob("*.md")
    if not any(
        part.startswith(".") or part in _NOT_OURS or part.endswith(".egg-info") for part in p.relative_to(ROOT).parts
    )
)


def code_keys() -> set[str]:
    """Every key Keys builds, with its variable parts named as the table names them."""
    keys, out = Keys("ROBOT"), set()
    for name, member in inspect.getmembers(Keys):
        if name.startswith("_") or name.endswith("_pattern") or name in ("root", "robot", "command_keys"):
            continue
        if isinstance(member, property):
            out.add(getattr(keys, name))
        elif name in ("health", "alive"):
            out.add(getattr(keys, name)("remote", "SERVICE").replace("/remote/", "/SITE/"))
        elif callable(member):
            out.add(getattr(keys, name)("CAM"))
    return {
        k.replace("farside/ROBOT", "farside/<robot>")
        .replace("CAM", "<cam>")
        .replace("SITE", "<site>")
        .replace("SERVICE", "<service>")
        for k in out
    }


def table_keys(text: str) -> set[str]:
    """Keys in the table's first column: `a/{b,c}` is two, `.../d` is a sibling of the key before it."""
    out: set[str] = set()
    for line in text.splitlines():
        if not line.startswith("| `farside/"):
            continue
        previous = ""
        for written in re.findall(r"`([^`]+)`", line.split("|")[1]):
            if written.startswith(".../"):
                written = previous.rsplit("/", 1)[0] + written[3:]
            braces = re.fullmatch(r"(.*)\{(.+)\}(.*)", written)
            out |= {braces[1] + part + braces[3] for part in braces[2].split(",")} if braces else {written}
            previous = written
    return out


def test_every_key_of_the_code_is_in_the_key_table_and_nothing_else() -> None:
    documented, built = table_keys(COMMON_README.read_text()), code_keys()
    assert built - documented == set(), "keys missing from common/README.md's key table"
    assert documented - built == set(), "keys in common/README.md's table that common/keys.py does not build"


def test_every_message_type_is_named_in_the_message_list() -> None:
    text = COMMON_README.read_text().split("### Messages", 1)[1]
    types = {
        name
        for name, cls in inspect.getmembers(messages, inspect.isclass)
        if issubclass(cls, messages.Message) and cls is not messages.Message and cls.__module__ == messages.__name__
    }
    named = set(re.findall(r"`([A-Z][A-Za-z]+)`", text))
    assert types - named == set(), "message types missing from common/README.md's message list"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_at_files_that_exist(doc: Path) -> None:
    for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", doc.read_text()):
        assert (doc.parent / target).exists(), f"{doc.relative_to(ROOT)} links to {target}, which does not exist"
