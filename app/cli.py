"""Service subcommands: serve, db, ingest, export, users, studies.

They join the `lorel` command through the "lorel.commands" entry points of pyproject.toml; lorel itself
never imports this package."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _settings(args=None, **overrides):
    from .settings import Settings

    if args is not None and getattr(args, "data_dir", None):
        overrides["data_dir"] = Path(args.data_dir)
    if args is not None and getattr(args, "database_url", None):
        overrides["database_url"] = args.database_url
    return Settings(**overrides)


def _store(settings, check: bool = True):
    from lorel.cli import CLIError
    from sqlalchemy.engine import make_url

    from .db import SchemaError, Store, check_schema

    u = make_url(settings.database_url)
    if check and u.get_backend_name() == "sqlite" and u.database not in (None, "", ":memory:") \
            and not Path(u.database).exists():
        # Opening it would leave an empty database file (and its folder) behind.
        raise CLIError(f"database {u.database} does not exist, so it has no lorel schema: run `lorel db upgrade` "
                       f"(or `lorel serve`, which upgrades) with the same --data-dir / LOREL_DATA_DIR first")
    store = Store(settings)
    if check:
        try:
            check_schema(store.engine)
        except SchemaError as exc:
            raise CLIError(str(exc)) from exc
    return store


def _upgrade(settings) -> str:
    from lorel.cli import CLIError
    from sqlalchemy.exc import OperationalError

    from .db import redacted, upgrade

    try:
        return upgrade(settings.database_url)
    except OperationalError as exc:
        raise CLIError(f"cannot reach database {redacted(settings.database_url)}: {exc.orig}") from exc


# Idle keep-alive connections are kept this long (uvicorn's 5 s default makes clients that pool connections,
# like the load benchmark's, race the server's close and see dropped requests).
KEEP_ALIVE_S = 30


# --- serve ---------------------------------------------------------------------------------------------------

def listen_socket(host: str, port: int):
    """The service's listening socket, bound here so that a taken port is one clear message, not a traceback."""
    import errno
    import socket

    from lorel.cli import CLIError

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise CLIError(f"cannot listen on {host!r}: {exc.strerror} (set --host or LOREL_HOST)") from exc
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: TIME_WAIT leftovers are fine
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise CLIError(f"port {port} on {host} is already in use: another `lorel serve` (or another program) "
                           f"is listening there. Stop it (`ss -ltnp 'sport = :{port}'` shows which), or choose "
                           f"another port with --port / LOREL_PORT") from exc
        raise CLIError(f"cannot listen on {host}:{port}: {exc.strerror}") from exc
    sock.set_inheritable(True)
    return sock


def _serve(args) -> int:
    import uvicorn

    overrides = {}
    if args.host:
        overrides["host"] = args.host
    if args.port is not None:
        overrides["port"] = args.port
    settings = _settings(args, **overrides)
    sock = listen_socket(settings.host, settings.port)  # first: a taken port fails before any other work
    try:
        if args.demo:
            from .demo import use_demo_models

            settings = use_demo_models(settings, args.demo_models)
        if not args.no_upgrade:
            rev = _upgrade(settings)
            print(f"database {settings.database_url.split('@')[-1]} at schema revision {rev}", flush=True)
        store = _store(settings)
        from .demo import ensure_demo, sign_in_links

        if args.demo:
            ensure_demo(store, episodes=args.demo_episodes, procedural_labels=args.procedural_labels,
                        workers=args.collect_workers)
        links = sign_in_links(store, demo=args.demo)
        banner = "\n" + "".join(f"  {title:<22} {url}\n" for title, url in links) + \
            f"  {'API docs':<22} {settings.base_url()}/docs\n"
        if args.workers > 1:
            return _serve_workers(args, settings, store, sock, banner)
        from .main import create_app

        class _Server(uvicorn.Server):
            async def startup(self, sockets=None):
                await super().startup(sockets)
                if self.started:  # the links last, where the eye lands once the server is up
                    print(banner, flush=True)

        config = uvicorn.Config(create_app(settings, store), host=settings.host, port=settings.port,
                                log_level=args.log_level, timeout_graceful_shutdown=5,
                                timeout_keep_alive=KEEP_ALIVE_S)
        try:
            _Server(config).run(sockets=[sock])
        finally:
            store.dispose()
        return 0
    finally:
        sock.close()


def _serve_workers(args, settings, store, sock, banner: str) -> int:
    import uvicorn
    from uvicorn.supervisors import Multiprocess

    from .main import SUPERVISOR_ENV

    store.dispose()
    print(banner, flush=True)
    # Worker processes build the app from LOREL_* variables, so pass on what the command line chose, and
    # who their parent is: they stop when it goes away (app.main.watch_parent).
    os.environ["LOREL_DATABASE_URL"] = settings.database_url
    os.environ["LOREL_DATA_DIR"] = str(settings.data_dir)
    os.environ["LOREL_HOST"], os.environ["LOREL_PORT"] = settings.host, str(settings.port)
    os.environ[SUPERVISOR_ENV] = str(os.getpid())
    config = uvicorn.Config("app.main:create_worker_app", factory=True, host=settings.host, port=settings.port,
                            workers=args.workers, log_level=args.log_level, timeout_graceful_shutdown=5,
                            timeout_keep_alive=KEEP_ALIVE_S)
    Multiprocess(config, sockets=[sock]).run()
    return 0


# --- db ------------------------------------------------------------------------------------------------------

def _db(args) -> int:
    from lorel.cli import CLIError

    from .db import current_revision, downgrade, head_revision, make_engine, redacted

    settings = _settings(args)
    if args.db_command == "upgrade":
        rev = _upgrade(settings)
        print(f"{redacted(settings.database_url)}: schema at revision {rev} (head {head_revision()})")
    elif args.db_command == "current":
        engine = make_engine(settings.database_url)
        try:
            cur = current_revision(engine)
        finally:
            engine.dispose()
        print(f"{redacted(settings.database_url)}: revision {cur or 'none (empty database)'}, code head "
              f"{head_revision()}")
    elif args.db_command == "downgrade":
        if not args.yes:
            raise CLIError("downgrade drops tables and their data; add --yes if you mean it")
        downgrade(settings.database_url, args.revision)
        print(f"{redacted(settings.database_url)}: downgraded to {args.revision}")
    return 0


# --- ingest / export -----------------------------------------------------------------------------------------

def _ingest(args) -> int:
    from lorel.cli import CLIError, print_json

    from .ingest import IngestError, ingest_folder

    settings = _settings(args)
    if args.format == "ros2":  # bags become episode files first (lorel/data/ros2.py), then ingest as usual
        from lorel.data.ros2 import Ros2BagError, convert_bags, options_from_args

        name = args.dataset or Path(args.dir).resolve().name
        out = args.episodes_out or str(settings.ingest_root / "ros2" / name)
        try:
            conv = convert_bags(args.dir, out, options_from_args(args), skip_bad=args.skip_bad)
        except Ros2BagError as exc:
            raise CLIError(str(exc)) from exc
        for p in conv["problems"]:
            print(f"skipped: {p}", file=sys.stderr)
        args.dir, args.dataset = out, name
    store = _store(settings)
    try:
        rep = ingest_folder(store, args.dir, dataset=args.dataset, procedural_labels=args.procedural_labels,
                            open_for_labelling=not args.closed, description=args.description)
    except IngestError as exc:
        raise CLIError(str(exc)) from exc
    finally:
        store.dispose()
    for p in rep.problems:
        print(f"skipped: {p}", file=sys.stderr)
    print_json(rep.as_dict())
    return 1 if rep.problems and not rep.added and not rep.already_present else 0


def _export(args) -> int:
    from lorel.cli import CLIError, print_json

    from .db import os_user
    from .export import ExportError, ExportFilters, export_dataset

    settings = _settings(args)
    store = _store(settings)
    f = ExportFilters(sources=args.source, drop_did_nothing=args.drop_did_nothing, drop_cant_tell=args.drop_cant_tell,
                      drop_nothing_phrases=args.drop_nothing_phrases, episodes=args.episodes)
    try:
        rec = export_dataset(store, args.dataset, args.out, f, created_by=f"cli:{os_user()}", progress=True)
    except ExportError as exc:
        raise CLIError(str(exc)) from exc
    finally:
        store.dispose()
    out = {"export_id": rec.id, "path": rec.path, "counts": rec.counts, "content_hash": rec.content_hash,
           "filters": rec.filters}
    if args.format == "lerobot":  # the snapshot stays the record of the export; LeRobot's layout is made from it
        from lorel.data.lerobot import LeRobotError, export_lerobot

        try:
            out["lerobot"] = export_lerobot(rec.path, args.lerobot_out or f"{rec.path}-lerobot")
        except LeRobotError as exc:
            raise CLIError(str(exc)) from exc
    print_json(out)
    return 0


# --- users / studies -----------------------------------------------------------------------------------------

def _users(args) -> int:
    from lorel.cli import CLIError, print_json
    from sqlalchemy import func, select

    from .models import Annotation, Annotator
    from .links import sign_in_url
    from .users import UserError, add_user, get_user, issue_token, revoke_tokens

    settings = _settings(args)
    store = _store(settings)
    try:
        if args.users_command == "add":
            try:
                with store.writing() as s:
                    a, token = add_user(s, args.name, "admin" if args.admin else args.role,
                                        lifetime=settings.user_token_lifetime)
                    role = a.role
            except UserError as exc:
                raise CLIError(str(exc)) from exc
            print(f"{role} {args.name!r} created. Sign-in link (shown once; only a hash is stored):")
            print(sign_in_url(settings, role, token))
            print(f"token: {token}")
        elif args.users_command == "link":
            with store.writing() as s:
                a = get_user(s, args.name)
                if a is None or a.name == "procedural":
                    raise CLIError(f"no user {args.name!r} (see `lorel users list`)")
                if args.revoke_old:
                    print(f"revoked {revoke_tokens(s, a)} earlier token(s)")
                token, role = issue_token(s, a, note="cli link", lifetime=settings.user_token_lifetime), a.role
            print(sign_in_url(settings, role, token))
        elif args.users_command == "revoke":
            with store.writing() as s:
                a = get_user(s, args.name)
                if a is None or a.name == "procedural":
                    raise CLIError(f"no user {args.name!r} (see `lorel users list`)")
                n = revoke_tokens(s, a)
            print(f"revoked {n} token(s) of {args.name!r}; `lorel users link {args.name}` makes a new one")
        elif args.users_command == "list":
            with store.reading() as s:
                counts = dict(s.execute(select(Annotation.annotator_id, func.count(Annotation.id))
                                        .group_by(Annotation.annotator_id)).all())
                rows = [{"id": a.id, "name": a.name, "role": a.role, "platform": a.platform,
                         "labels": counts.get(a.id, 0), "active": a.active}
                        for a in s.scalars(select(Annotator).order_by(Annotator.id))]
            print_json(rows)
    finally:
        store.dispose()
    return 0


def _studies(args) -> int:
    from lorel.cli import CLIError, print_json
    from sqlalchemy import select

    from .models import Dataset
    from .links import study_link
    from .users import UserError, add_study

    settings = _settings(args)
    store = _store(settings)
    try:
        with store.writing() as s:
            ds_id = None
            if args.dataset:
                ds_id = s.scalar(select(Dataset.id).where(Dataset.name == args.dataset))
                if ds_id is None:
                    raise CLIError(f"no dataset {args.dataset!r}")
            try:
                st, key = add_study(s, args.name, args.platform, dataset_id=ds_id,
                                    episodes_per_worker=args.episodes, completion_code=args.code,
                                    max_participants=args.participants)
            except UserError as exc:
                raise CLIError(str(exc)) from exc
            out = {"study": st.name, "platform": st.platform, "episodes_per_worker": st.episodes_per_worker,
                   "max_participants": st.max_participants,
                   "completion_code": st.completion_code, "key": key, "link": study_link(settings, st.platform, key)}
    finally:
        store.dispose()
    print_json(out)
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", help="default: LOREL_DATA_DIR or ./data")
    p.add_argument("--database-url", help="default: LOREL_DATABASE_URL or a SQLite file in the data dir")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the annotation service (upgrades the database first)")
    _common(p)
    p.add_argument("--demo", action="store_true",
                   help="if the store has no dataset, simulate a small one and ingest it; print demo sign-in links")
    p.add_argument("--demo-episodes", type=int, default=24)
    p.add_argument("--procedural-labels", action="store_true", help="with --demo: also load the simulator's labels")
    p.add_argument("--demo-models", help="with --demo: the demo checkpoints' folder (default models/demo/); used "
                                         "unless LOREL_REWARD_CHECKPOINT / LOREL_DYNAMICS_CHECKPOINT are set")
    p.add_argument("--collect-workers", type=int, default=2)
    p.add_argument("--host", help="default: LOREL_HOST or 127.0.0.1")
    p.add_argument("--port", type=int, help="default: LOREL_PORT or 8000")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    p.add_argument("--no-upgrade", action="store_true", help="refuse to start on an old schema instead of upgrading")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=_serve)

    p = sub.add_parser("db", help="database schema: upgrade, current, downgrade")
    dsub = p.add_subparsers(dest="db_command", required=True)
    _common(dsub.add_parser("upgrade", help="apply all migrations (creates the SQLite file if needed)"))
    _common(dsub.add_parser("current", help="print the schema revision"))
    d = dsub.add_parser("downgrade", help="revert to a revision (base = empty)")
    _common(d)
    d.add_argument("revision")
    d.add_argument("--yes", action="store_true")
    p.set_defaults(func=_db)

    p = sub.add_parser("ingest", help="register a folder of MCAP episodes as a dataset (idempotent)")
    _common(p)
    p.add_argument("dir")
    p.add_argument("--dataset", help="dataset name (default: the folder's name)")
    p.add_argument("--procedural-labels", action="store_true",
                   help="store each episode's simulator label as an annotation by the 'procedural' annotator")
    p.add_argument("--closed", action="store_true", help="do not offer these episodes to annotators")
    p.add_argument("--description", default="")
    p.add_argument("--format", choices=["lorel", "ros2"], default="lorel",
                   help="ros2: DIR holds ROS 2 bags, converted to episode files first (see the ROS 2 options)")
    p.add_argument("--episodes-out", help="with --format ros2: folder for the converted episode files "
                                          "(default: EPISODES_ROOT/ros2/DATASET, so that ingest accepts it)")
    from lorel.data.ros2 import add_arguments as ros2_arguments

    ros2_arguments(p)
    p.set_defaults(func=_ingest)

    p = sub.add_parser("export", help="write a dataset snapshot from the store, with filters (recorded)")
    _common(p)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", required=True, help="new snapshot folder")
    p.add_argument("--source", nargs="+", choices=["human", "procedural"], default=["human", "procedural"])
    p.add_argument("--drop-did-nothing", action="store_true")
    p.add_argument("--drop-cant-tell", action="store_true")
    p.add_argument("--drop-nothing-phrases", action="store_true", help="drop labels containing a 'nothing' phrase")
    p.add_argument("--episodes", choices=["all", "labelled", "complete"], default="all")
    p.add_argument("--format", choices=["snapshot", "lerobot"], default="snapshot",
                   help="lerobot: also write a LeRobot v3 dataset from the snapshot (each label's instruction as "
                        "its episode's task)")
    p.add_argument("--lerobot-out", help="with --format lerobot: the dataset folder (default: OUT-lerobot)")
    p.set_defaults(func=_export)

    p = sub.add_parser("users", help="annotators and admins: add, link (new sign-in link), revoke, list")
    usub = p.add_subparsers(dest="users_command", required=True)
    u = usub.add_parser("add", help="a new annotator (or --admin, or --role planner for robot clients); "
                                    "prints its sign-in link once")
    _common(u)
    u.add_argument("name")
    u.add_argument("--admin", action="store_true", help="the same as --role admin")
    u.add_argument("--role", choices=["annotator", "admin", "planner"], default="annotator",
                   help="planner: a robot or client program that may call POST /api/plan and nothing else")
    u = usub.add_parser("link", help="a new sign-in link (tokens are stored hashed, old ones cannot be shown)")
    _common(u)
    u.add_argument("name")
    u.add_argument("--revoke-old", action="store_true")
    u = usub.add_parser("revoke", help="end every token of a user now (sign-in links and crowd sessions)")
    _common(u)
    u.add_argument("name")
    _common(usub.add_parser("list"))
    p.set_defaults(func=_users)

    p = sub.add_parser("studies", help="create a crowd study link (MTurk / Prolific)")
    _common(p)
    p.add_argument("name")
    p.add_argument("--platform", choices=["mturk", "prolific", "other"], default="prolific")
    p.add_argument("--dataset")
    p.add_argument("--episodes", type=int, default=10, help="episodes per worker before the completion code")
    p.add_argument("--participants", type=int, default=100,
                   help="at most this many worker ids may join (new ones beyond it are refused)")
    p.add_argument("--code", help="completion code (default: random)")
    p.set_defaults(func=_studies)
