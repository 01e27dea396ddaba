"""`lorel serve --demo`: a small simulated dataset and demo users, so a fresh clone has something to label."""

from __future__ import annotations

from sqlalchemy import func, select

from .db import Store
from .ingest import ingest_folder
from .models import Annotator, Dataset
from .links import sign_in_url
from .users import add_user, get_user, issue_token

DEMO_DATASET = "demo"
DEMO_SEED = 0


def ensure_demo(store: Store, *, episodes: int = 24, procedural_labels: bool = False, workers: int = 2) -> None:
    """Collect and ingest the demo episodes unless the store already has a dataset (resumable: both steps are)."""
    with store.reading() as s:
        datasets = s.scalar(select(func.count(Dataset.id)))
        demo = s.scalar(select(Dataset).where(Dataset.name == DEMO_DATASET))
    if datasets and demo is None:
        return  # a real store: leave it alone
    from lorel.data.collect import CollectConfig, collect

    out = store.settings.data_dir / "episodes" / DEMO_DATASET
    if demo is None or not any(out.glob("*.mcap")):
        print(f"demo: simulating {episodes} random-policy episodes into {out} (a minute or so) ...", flush=True)
    collect(CollectConfig(out=str(out), episodes=episodes, seed=DEMO_SEED, workers=workers), progress=True)
    rep = ingest_folder(store, out, dataset=DEMO_DATASET, procedural_labels=procedural_labels,
                        description="simulated tabletop episodes (uniform random policy) made by `lorel serve --demo`")
    print(f"demo: dataset '{DEMO_DATASET}': {rep.added} episodes added, {rep.already_present} already there"
          + (f", {rep.procedural_labels_added} procedural labels" if procedural_labels else ""), flush=True)
    for p in rep.problems:
        print(f"demo: skipped {p}", flush=True)


def _user_link(store: Store, name: str, role: str, note: str) -> str:
    with store.writing() as s:
        a = get_user(s, name)
        if a is None:
            a, token = add_user(s, name, role)
        else:
            token = issue_token(s, a, note=note)
        role = a.role
    return sign_in_url(store.settings, role, token)


def sign_in_links(store: Store, *, demo: bool) -> list[tuple[str, str]]:
    """Links to print at start-up. Tokens are stored hashed, so each start issues new ones (old ones stay valid)."""
    if demo:
        return [("annotator sign-in:", _user_link(store, "demo", "annotator", "serve --demo")),
                ("admin sign-in:", _user_link(store, "admin", "admin", "serve --demo"))]
    with store.reading() as s:
        has_admin = s.scalar(select(Annotator.id).where(Annotator.role == "admin").limit(1)) is not None
    if not has_admin:
        return [("admin sign-in (new):", _user_link(store, "admin", "admin", "first start"))]
    base = store.settings.base_url()
    return [("annotator page:", f"{base}/annotate"), ("admin page:", f"{base}/admin"),
            ("sign-in links:", "lorel users add NAME [--admin]  /  lorel users link NAME")]
