"""README's demo client snippets (curl and Python), run as written against a real `lorel serve --demo` process;
only the base URL and the token are put in."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from .demo_fixtures import demo_models, demo_runs, demo_server, demo_text_cache  # noqa: F401

README = Path(__file__).resolve().parents[2] / "README.md"


def snippet(name: str) -> str:
    """The indented block after the <!-- demo-client:NAME --> marker."""
    text = README.read_text()
    m = re.search(rf"<!-- demo-client:{name} -->\n((?:    .*\n|\n)+)", text)
    assert m, f"README.md has no demo-client:{name} block"
    return textwrap.dedent(m.group(1)).strip() + "\n"


def _fill(code: str, base: str, token: str) -> str:
    assert code.count("http://127.0.0.1:8000") >= 1 and "lorel_..." in code
    return code.replace("http://127.0.0.1:8000", base).replace("lorel_...", token)


def test_the_curl_snippet_gets_a_plan(demo_server):
    base, token, _, _ = demo_server
    code = _fill(snippet("curl"), base, token)
    p = subprocess.run(["bash", "-euo", "pipefail", "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    plan = json.loads(p.stdout)
    assert len(plan["actions"]) == 20 and 0 <= plan["predicted_reward"] <= 1
    assert plan["options"]["samples"] == 200  # the sim preset: nothing but the instruction and the image sent


def test_the_python_snippet_gets_a_plan_and_runs_it(demo_server):
    base, token, _, _ = demo_server
    code = _fill(snippet("python"), base, token)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    first, second = p.stdout.strip().splitlines()
    assert re.match(r"reward [01]\.\d{3} in \d+\.\d s; first action \[", first), first
    assert re.search(r"/api/demo/videos/[0-9a-f]{32}\.webm$", second), second


def test_the_snippets_are_found():
    with pytest.raises(AssertionError):
        snippet("nosuch")
    assert "api/plan" in snippet("curl") and "api/plan" in snippet("python")
