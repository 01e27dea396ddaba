"""The annotator's loop: take the next episode under a lease, submit its label."""

from __future__ import annotations

from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, Body, Path, Response

from .. import gold, label_order, queue
from ..deps import SettingsDep, StoreDep, TokenDep, authenticate, unauthorized
from ..rawsql import direct
from ..users import hash_token, is_crowd_token, token_ok
from ..schemas import Message, NextTaskIn, NextTaskOut, SubmitIn, SubmitOut, TaskOut
from .common import annotation_out, episode_out, progress_out

router = APIRouter(prefix="/api", tags=["annotate"])
ERRORS = {401: {"model": Message}, 403: {"model": Message}, 404: {"model": Message}, 409: {"model": Message},
          422: {"description": "invalid input"}}


@router.post("/tasks/next", response_model=NextTaskOut, responses=ERRORS)
async def next_task(token: TokenDep, store: StoreDep, settings: SettingsDep,
                    body: Annotated[NextTaskIn | None, Body()] = None) -> NextTaskOut:
    """Lease the next episode that still needs labels (or return the live lease this annotator holds)."""
    body = body or NextTaskIn()
    if not store.is_sqlite and settings.queue_order == "default" and not is_crowd_token(token):
        done = await store.run_read(_next_in_one_call, token, body, settings)
        if done is not None:
            return done
    checked = False  # a crowd worker's gold standing, checked outside the write transaction (app.gold)
    while True:
        done = await store.run_write(_next_in_transaction, token, body, settings, checked)
        if isinstance(done, NextTaskOut):
            return done
        # The pause check may store text embeddings, so it runs between transactions (nothing was written) and in
        # a thread (it may encode texts).
        user, opts = done
        await anyio.to_thread.run_sync(gold.check_not_paused, store, user, opts)  # 403 for a paused worker
        checked = True


def _next_in_one_call(conn, token: str, body: NextTaskIn, settings) -> NextTaskOut | None:
    """PostgreSQL, a caller without a study, the default order: the whole of next in one statement
    (app.queue.next_in_one_call), or None to run the usual transaction (a crowd session whose token does not say
    so: app.users.CROWD_TOKEN_PREFIX)."""
    if not token_ok(token):
        raise unauthorized()
    done = queue.next_in_one_call(conn, hash_token(token), target=settings.annotations_per_episode,
                                  lease_seconds=settings.lease_seconds, dataset_id=body.dataset_id,
                                  external_assignment_id=body.external_assignment_id)
    if done == queue.SIGN_IN_FAILED:
        raise unauthorized()
    if done == queue.NEEDS_TRANSACTION:
        return None
    task, prog = done
    return _answer(task, prog, settings)


def _next_in_transaction(s, token: str, body: NextTaskIn, settings, checked: bool):
    """next_task's write transaction: the answer, or (user, study options) when the gold pause check must run
    first."""
    # Signing in takes the queue's first lock (the annotator's row) in the same statement (app.queue).
    caller = authenticate(direct(s), token, lock=True)
    study = caller.study
    opts = gold.study_options(s, study.id) if study is not None else None  # gold and order options
    if checked or opts is None or opts.gold_pause_below is None:
        return _lease(s, caller, opts, body, settings)
    return caller.user, opts


def _lease(s, caller, opts, body: NextTaskIn, settings) -> NextTaskOut:
    """The body of next_task, in its write transaction, after sign-in."""
    target, lease, study = settings.annotations_per_episode, settings.lease_seconds, caller.study
    # A crowd session works on its study's dataset (all open ones when it names none), whatever it asks.
    dataset_id = study.dataset_id if study is not None else body.dataset_id
    order = label_order.order_for(settings.queue_order, opts)
    # Progress and the live lease in one statement, and without study options (no gold) the first candidate
    # too: the queue need not read them again (see below).
    prog, live, *first = queue.progress_and_live(s, caller.user, target=target, dataset_id=dataset_id, study=study,
                                                 order=order if opts is None else None)
    if prog.goal is not None and prog.done >= prog.goal:
        return NextTaskOut(task=None, progress=progress_out(prog),
                           message="You have labelled all the episodes this study asks for.")
    if study is not None and prog.done == 0:
        # An identity that has not submitted yet may be invented: it holds one episode, briefly.
        lease = min(lease, settings.crowd_first_lease_seconds)
    task = None if opts is None else gold.next_gold_task(
        s, caller.user, opts, lease_seconds=lease, external_assignment_id=body.external_assignment_id)
    if task is None:
        # The live lease read above serves unless gold was asked: it read the clock again, and a lease that
        # expired in between must not be resumed, so the queue reads it again then.
        reuse = {"live": live, "candidate": first[0]} if opts is None else {}
        task = queue.next_task(s, caller.user, target=target, lease_seconds=lease, dataset_id=dataset_id,
                               study=study, external_assignment_id=body.external_assignment_id, locked=True,
                               order=order, **reuse)
    return _answer(task, prog, settings)


def _answer(task, prog, settings) -> NextTaskOut:
    """next's answer: the task (new or resumed) with the progress read before its lease, or none."""
    if task is None:
        return NextTaskOut(task=None, progress=progress_out(prog),
                           message="No episodes need labels right now. Thank you!")
    out = TaskOut(assignment_id=task.assignment.id, lease_expires_at=task.assignment.lease_expires_at,
                  resumed=task.resumed, episode=episode_out(task.episode, settings))
    if not task.resumed:
        prog.available = max(0, prog.available - 1)
    return NextTaskOut(task=out, progress=progress_out(prog))


@router.post("/assignments/{assignment_id}/submit", response_model=SubmitOut, status_code=201,
             responses={200: {"model": SubmitOut, "description": "an identical earlier submit (nothing stored)"},
                        **ERRORS})
async def submit(assignment_id: Annotated[int, Path(ge=1, le=2**31 - 1)], body: SubmitIn, token: TokenDep,
                 store: StoreDep, settings: SettingsDep, response: Response) -> SubmitOut:
    """Store the label of a leased episode. Repeating the same submit (retry, double click) stores nothing new."""
    one_call = not store.is_sqlite and not is_crowd_token(token)  # a crowd session needs the transaction
    done = await store.run_read(_submit_in_one_call, assignment_id, body, token, settings) if one_call else None
    out, created = done or await store.run_write(_submit_in_transaction, assignment_id, body, token, settings)
    if not created:
        response.status_code = 200
    return out


def _submit_in_one_call(conn, assignment_id: int, body: SubmitIn, token: str, settings):
    """PostgreSQL, a caller without a study: the whole submit in one statement (app.queue.submit_in_one_call),
    or None to run the usual transaction (a crowd session; a label the checks refuse, so that a token that does
    not sign in is still answered 401 first)."""
    if not token_ok(token):
        raise unauthorized()
    try:
        done = queue.submit_in_one_call(conn, hash_token(token), assignment_id, body.instruction,
                                        did_nothing=body.did_nothing, cant_tell=body.cant_tell,
                                        target=settings.annotations_per_episode,
                                        max_chars=settings.max_instruction_chars)
    except queue.Invalid:
        return None
    if done == queue.SIGN_IN_FAILED:
        raise unauthorized()
    if done == queue.NEEDS_TRANSACTION:
        return None
    ann, created, prog = done
    return SubmitOut(annotation=annotation_out(ann, duplicate=not created), progress=progress_out(prog)), created


def _submit_in_transaction(s, assignment_id: int, body: SubmitIn, token: str, settings) -> tuple[SubmitOut, bool]:
    target = settings.annotations_per_episode
    caller = authenticate(direct(s), token, lock=True)
    # Gold leases exist only in crowd studies (app.gold): other callers skip the lookup.
    done = None if caller.study is None else gold.submit_gold(
        s, caller.user, assignment_id, body.instruction, did_nothing=body.did_nothing, cant_tell=body.cant_tell,
        max_chars=settings.max_instruction_chars)
    study = caller.study
    dataset_id = study.dataset_id if study is not None else None
    if done is not None:
        ann, created = done
        prog = queue.progress(s, caller.user, target=target, dataset_id=dataset_id, study=study)
    else:  # the progress comes with the submit's own statements (app.queue)
        ann, created, prog = queue.submit_with_progress(
            s, caller.user, assignment_id, body.instruction, did_nothing=body.did_nothing, cant_tell=body.cant_tell,
            target=target, max_chars=settings.max_instruction_chars, dataset_id=dataset_id, study=study, locked=True)
    return SubmitOut(annotation=annotation_out(ann, duplicate=not created), progress=progress_out(prog)), created
