"""The docs stay true: docstrings on the public API, a full CLI reference, a strict site build."""

from __future__ import annotations

import importlib.util
import inspect
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

import dilu
import dilu.testing

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

# Names exempt from the docstring rule, each with the reason.
UNDOCUMENTED = {"__version__": "package metadata: a version string has no docstring of its own"}


def _hook() -> ModuleType:
    spec = importlib.util.spec_from_file_location("cli_help", DOCS / "hooks" / "cli_help.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _own_docstring(module: ModuleType, name: str) -> str | None:
    """The docstring written for ``module.name`` itself, never one inherited from a base."""
    obj: Any = getattr(module, name)
    if inspect.isclass(obj):
        return vars(obj).get("__doc__")
    if inspect.isfunction(obj) or inspect.ismodule(obj):
        return obj.__doc__
    # A constant: its docstring is the string literal after its assignment, which only
    # static analysis sees (griffe, the library mkdocstrings uses).
    griffe = pytest.importorskip("griffe")
    package = griffe.load(module.__name__, search_paths=[str(ROOT / "src")])
    member = package[name]
    target = member.final_target if member.is_alias else member
    return target.docstring.value if target.docstring else None


@pytest.mark.parametrize(
    ("module", "name"),
    [(dilu, n) for n in dilu.__all__ if n not in UNDOCUMENTED]
    + [(dilu.testing, n) for n in dilu.testing.__all__],
    ids=lambda v: v if isinstance(v, str) else v.__name__,
)
def test_every_exported_name_has_a_docstring(module: ModuleType, name: str) -> None:
    doc = _own_docstring(module, name)
    assert doc and doc.strip(), f"{module.__name__}.{name} has no docstring"


def test_docstrings_pass_the_linter() -> None:
    """ruff's pydocstyle rules (Google convention), with the project's own ignores."""
    pytest.importorskip("ruff")
    if sys.version_info >= (3, 11):
        import tomllib
    else:
        tomllib = pytest.importorskip("tomli")
    lint = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["ruff"]
    ignored = [code for code in lint["lint"].get("ignore", []) if code.startswith("D")]
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--select", "D", "--ignore", ",".join(ignored)]
        + ["--output-format", "concise", "src"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _command_paths(hook: ModuleType, parser: Any, prefix: str = "") -> list[str]:
    paths = []
    for name, sub in hook.sub_commands(parser).items():
        path = f"{prefix}{name}"
        paths += [path, *_command_paths(hook, sub, path + " ")]
    return paths


def test_cli_reference_covers_every_command() -> None:
    from dilu.cli import build_parser

    hook = _hook()
    page = (DOCS / "cli.md").read_text(encoding="utf-8")
    marked = re.findall(r"<!--\s*dilu-help:\s*([\w -]+?)\s*-->", page)
    commands = _command_paths(hook, build_parser())
    assert commands, "dilu has no sub-commands"
    assert sorted(marked) == sorted(commands), "docs/cli.md needs one dilu-help marker per command"
    for command in commands:
        assert re.search(rf"^#+ dilu {command}$", page, re.MULTILINE), f"no section for {command}"


def test_cli_help_hook_renders_real_help_and_rejects_unknown_commands() -> None:
    hook = _hook()
    page = hook.on_page_markdown("before\n<!-- dilu-help: drive -->\nafter")
    assert page.startswith("before\n```text\nusage: dilu drive")
    assert "--max-steps" in page and page.endswith("```\nafter")
    assert max(len(line) for line in page.splitlines()) <= 88
    nested = hook.on_page_markdown("<!-- dilu-help: memory init -->")
    assert nested.startswith("```text\nusage: dilu memory init")
    with pytest.raises(KeyError, match="no 'fly' command"):
        hook.on_page_markdown("<!-- dilu-help: fly -->")
    with pytest.raises(KeyError, match="'dilu drive' has no 'fly' command"):
        hook.on_page_markdown("<!-- dilu-help: drive fly -->")


def test_pages_link_only_to_pages_that_exist() -> None:
    """A quick check of relative links without building; the strict build checks the rest."""
    broken = []
    for page in DOCS.rglob("*.md"):
        for target in re.findall(r"\]\(([^)#\s]+\.md)(?:#[^)]*)?\)", page.read_text("utf-8")):
            if not (page.parent / target).is_file():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert not broken, broken


@pytest.mark.slow
def test_site_builds_strictly(tmp_path: Path) -> None:
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        pytest.importorskip(module)
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    cli = (tmp_path / "cli" / "index.html").read_text(encoding="utf-8")
    assert "usage: dilu drive" in cli, "the CLI help was not rendered into the reference"
    api = (tmp_path / "api" / "index.html").read_text(encoding="utf-8")
    assert "DriverAgent" in api and "doc-heading" in api, "the API reference is empty"


def _paragraphs(path: Path) -> list[str]:
    return [" ".join(p.split()) for p in path.read_text(encoding="utf-8").split("\n\n")]


def test_pages_say_what_the_contract_checks_reject() -> None:
    """Users writing their own backend learn the checker's rules before they trip on them."""
    for page in (ROOT / "README.md", DOCS / "interfaces" / "llm.md"):
        assert any(
            "check_llm_client" in p and "max_tokens" in p and "fail" in p for p in _paragraphs(page)
        ), f"{page.name} must say that check_llm_client fails a client ignoring max_tokens"
    memory = (DOCS / "interfaces" / "memory.md").read_text(encoding="utf-8")
    assert "`default_embedder()`" in memory
    assert "`dilu.testing.MemoryContractError`" in memory
