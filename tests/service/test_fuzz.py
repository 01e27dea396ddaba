"""Property-based fuzzing of every operation in the OpenAPI schema (schemathesis): no 5xx, and responses match
the schema. Bounded to a few examples per operation so the whole run takes about a minute."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance

from .conftest import make_settings, seed

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def fuzz_env(tmp_path_factory, sqlite_template, small_episode_dir):
    import shutil

    from fastapi.testclient import TestClient

    from app.db import Store
    from app.main import create_app

    root = tmp_path_factory.mktemp("fuzz")
    shutil.copy(sqlite_template, root / "lorel.db")
    store = Store(make_settings(f"sqlite:///{root / 'lorel.db'}", root), pool_size=5, max_overflow=20)
    sd = seed(store, small_episode_dir, procedural=True)
    (root / "more").mkdir()  # something for the ingest operation to find inside the data dir
    app = create_app(store.settings, store)
    with TestClient(app) as c:  # leave some real rows for the fuzzer to hit
        h = {"Authorization": f"Bearer {sd.annotator_tokens[0]}"}
        t = c.post("/api/tasks/next", headers=h).json()["task"]
        c.post(f"/api/assignments/{t['assignment_id']}/submit", headers=h, json={"instruction": "open drawer"})
    yield app, sd
    store.dispose()


def _operations(app):
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    return [r.ok() for r in schema.get_all_operations()]


@pytest.mark.parametrize("mode", ["positive", "negative"])
def test_no_server_errors(fuzz_env, mode):
    """Schema-conforming (positive) and schema-violating (negative) requests to every operation, as an admin."""
    from hypothesis import given
    from schemathesis import GenerationMode

    app, sd = fuzz_env
    headers = {"Authorization": f"Bearer {sd.admin_token}"}
    failures = []
    ops = _operations(app)
    assert len(ops) >= 20

    for op in ops:
        documented = {str(k) for k in (op.definition.raw.get("responses") or {})}

        @given(case=op.as_strategy(generation_mode=GenerationMode(mode)))
        @settings(max_examples=25 if mode == "positive" else 15, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def run(case):
            response = case.call(headers=headers)
            # A 503 the operation documents (the planner without trained models) is an answer, not a crash.
            assert response.status_code < 500 or (response.status_code == 503 and "503" in documented), \
                f"{response.status_code}: {response.text[:300]}"
            if mode == "positive" and response.status_code < 400:
                case.validate_response(response, checks=[response_schema_conformance, status_code_conformance])

        try:
            run()
        except Exception as exc:  # noqa: BLE001 - gather every operation's failure, then report them all
            failures.append(f"{op.method.upper()} {op.path}: {str(exc)[:800]}")
    assert not failures, "\n\n".join(failures)
