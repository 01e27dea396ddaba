"""The service joins `lorel` through entry points: present, missing and broken service packages,
and no module of the library importing the service."""

from __future__ import annotations

import ast
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from lorel import cli

ROOT = Path(__file__).resolve().parents[2]


def test_the_installed_service_commands_come_from_entry_points():
    choices = cli.build_parser()._subparsers._group_actions[0].choices
    for name in ("serve", "db", "ingest", "export", "users", "studies"):
        assert name in choices
        assert "unavailable" not in (choices[name].description or "")
    # ...and they really are the service's parsers, not stand-ins
    assert "--demo" in choices["serve"].format_help()


def _with_entry_points(monkeypatch, *eps):
    monkeypatch.setattr(cli, "entry_points", lambda group: [e for e in eps if e.group == group])


def test_a_missing_service_package_says_so(monkeypatch, capsys):
    _with_entry_points(monkeypatch, EntryPoint("serve", "lorel_no_such_service.cli:register", cli.ENTRY_POINT_GROUP),
                       EntryPoint("users", "lorel_no_such_service.cli:register", cli.ENTRY_POINT_GROUP))
    assert cli.main(["serve", "--demo"]) == 2
    err = capsys.readouterr().err
    assert "lorel serve" in err and "'lorel_no_such_service'" in err and "not installed" in err
    assert cli.main(["users", "add", "x"]) == 2
    assert "lorel users" in capsys.readouterr().err
    # the library's own commands still work
    assert "plan" in cli.build_parser()._subparsers._group_actions[0].choices


def test_a_broken_service_package_says_why(monkeypatch, tmp_path, capsys):
    pkg = tmp_path / "lorel_broken_service"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "cli.py").write_text("import lorel_dependency_that_is_gone\n\ndef register(sub):\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    _with_entry_points(monkeypatch, EntryPoint("serve", "lorel_broken_service.cli:register", cli.ENTRY_POINT_GROUP))
    assert cli.main(["serve"]) == 2
    err = capsys.readouterr().err
    assert "failed to load" in err and "lorel_dependency_that_is_gone" in err and "not installed" not in err
    help_text = cli.build_parser().format_help()
    assert "unavailable" in help_text


def test_a_register_that_raises_is_reported_not_fatal(monkeypatch, tmp_path, capsys):
    pkg = tmp_path / "lorel_raising_service.py"
    pkg.write_text("def register(sub):\n    raise RuntimeError('settings file is corrupt')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    _with_entry_points(monkeypatch, EntryPoint("serve", "lorel_raising_service:register", cli.ENTRY_POINT_GROUP))
    assert cli.main(["serve"]) == 2
    assert "RuntimeError: settings file is corrupt" in capsys.readouterr().err


def test_the_library_never_imports_the_service():
    offenders = []
    for f in sorted((ROOT / "lorel").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "import_module" and node.args \
                    and isinstance(node.args[0], ast.Constant):
                names = [str(node.args[0].value)]
            offenders += [f"{f.relative_to(ROOT)}: {n}" for n in names if n == "app" or n.startswith("app.")]
    assert not offenders, offenders


@pytest.mark.parametrize("a, b", [("lorel/eval/methods.py", "lorel/eval/runner.py")])
def test_no_import_circle_in_the_evaluation(a, b):
    def imports(path):
        tree = ast.parse((ROOT / path).read_text())
        return {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}

    stem = lambda p: Path(p).stem  # noqa: E731
    assert not (stem(b) in imports(a) and stem(a) in imports(b))
