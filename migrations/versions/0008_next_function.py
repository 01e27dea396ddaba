"""PostgreSQL: the next task in one call (lorel_next), for the annotators' hot route.

The route's transaction took five round trips (BEGIN, sign-in with the annotator's lock, progress with the live
lease and the first candidate, the lease, COMMIT); with submit already one call (0007) these were five of a
label's seven. This function does app.queue.next_task's steps for a caller without a study, in the default
order, in the same order inside one statement, which is its own transaction: the annotator's row is locked
first; progress and the live lease are read after that lock; the candidate search locks its episode (SKIP
LOCKED, as the queue's), and the lease, a statement of its own, counts that episode's live leases with a
snapshot taken after the lock (read committed, a volatile function), so it sees every lease committed before;
an episode found full is skipped and the search runs again, as in next_task. The clock is read after each lock.
The candidate search is app.queue's statement written out (same conditions, same order, same use of the kept
lease counts of 0006); app.queue.next_task stays the code for SQLite, crowd sessions (status 'study': the route
runs its usual transaction), the "informative" order and every other caller. The same API tests run against
both (tests/service/test_api.py, test_capacity.py, test_queue_counts.py).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-15
"""
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

# The candidate search, with or without the dataset condition (two statements, so that each keeps its own
# index: app.models.Episode's (human_labels, id) and (dataset_id, human_labels, id), read backwards).
_SEARCH = """
            SELECT e.id, e.dataset_id, e.key, e.cameras, e.num_frames, e.num_steps, e.frame_width,
                   e.frame_height, e.fps, e.meta, e.human_labels INTO ep
            FROM episodes e JOIN datasets d ON d.id = e.dataset_id
            WHERE d.open_for_labelling IS true AND e.human_labels < p_target
              AND NOT EXISTS (SELECT 1 FROM annotations x WHERE x.episode_id = e.id AND x.annotator_id = me)
              AND e.human_labels + (CASE WHEN e.open_leases = 0 THEN 0
                                         WHEN e.open_leases_end > now_ THEN e.open_leases
                                         ELSE (SELECT count(o.id) FROM assignments o
                                               WHERE o.episode_id = e.id AND o.annotator_id <> me
                                                 AND o.state = 'leased' AND o.lease_expires_at > now_) END)
                  < p_target
              AND e.id <> ALL (tried)@DATASET@
            ORDER BY e.human_labels DESC, e.id DESC LIMIT 1
            FOR UPDATE OF e SKIP LOCKED;"""

NEXT = """
CREATE FUNCTION lorel_next(p_token_hash varchar, p_target integer, p_lease_seconds double precision,
                           p_dataset_id integer, p_ext varchar, p_now timestamptz)
RETURNS TABLE (status text, annotator_id integer, done bigint, mine bigint, resumed boolean, lease_id integer,
               lease_leased_at timestamptz, lease_expires_at timestamptz, id integer, dataset_id integer,
               key varchar, cameras json, num_frames integer, num_steps integer, frame_width integer,
               frame_height integer, fps double precision, meta json, human_labels integer)
LANGUAGE plpgsql VOLATILE AS $$
#variable_conflict use_column
DECLARE
    tok record;
    ep record;
    me integer;
    now_ timestamptz;
    tried integer[] := '{}';
    new_id integer;
BEGIN
    SELECT a.id, a.active, t.revoked_at, t.expires_at, t.study_id INTO tok
    FROM tokens t JOIN annotators a ON a.id = t.annotator_id
    WHERE t.token_hash = p_token_hash FOR UPDATE OF a;
    IF NOT FOUND THEN
        status := 'unauthorized';
        RETURN NEXT;
        RETURN;
    END IF;
    now_ := coalesce(p_now, clock_timestamp());
    IF tok.revoked_at IS NOT NULL OR NOT tok.active
       OR (tok.expires_at IS NOT NULL AND tok.expires_at <= now_) THEN
        status := 'unauthorized';
        RETURN NEXT;
        RETURN;
    END IF;
    me := tok.id;
    annotator_id := me;
    IF tok.study_id IS NOT NULL THEN
        status := 'study';
        RETURN NEXT;
        RETURN;
    END IF;
    -- progress (app.queue._statements' "progress"), then the live lease, both read after the annotator's lock
    SELECT (SELECT count(x.id) FROM annotations x WHERE x.annotator_id = me AND x.source = 'human'),
           (SELECT count(y.id) FROM annotations y JOIN episodes ye ON ye.id = y.episode_id
                JOIN datasets yd ON yd.id = ye.dataset_id
            WHERE y.annotator_id = me AND yd.open_for_labelling IS true AND ye.human_labels < p_target
              AND (p_dataset_id IS NULL OR ye.dataset_id = p_dataset_id))
    INTO done, mine;
    SELECT s.id AS lease_id, s.leased_at, s.lease_expires_at, e.id, e.dataset_id, e.key, e.cameras,
           e.num_frames, e.num_steps, e.frame_width, e.frame_height, e.fps, e.meta, e.human_labels INTO ep
    FROM assignments s JOIN episodes e ON e.id = s.episode_id
    WHERE s.annotator_id = me AND s.state = 'leased' AND s.lease_expires_at > now_
      AND (p_dataset_id IS NULL OR e.dataset_id = p_dataset_id)
    ORDER BY s.id LIMIT 1;
    IF FOUND THEN
        resumed := true;
        lease_id := ep.lease_id;
        lease_leased_at := ep.leased_at;
        lease_expires_at := ep.lease_expires_at;
    ELSE
        resumed := false;
        LOOP
            IF p_dataset_id IS NULL THEN@SEARCH_ALL@
            ELSE@SEARCH_DATASET@
            END IF;
            IF NOT FOUND THEN
                status := 'none';
                RETURN NEXT;
                RETURN;
            END IF;
            now_ := coalesce(p_now, clock_timestamp());
            lease_leased_at := now_;
            lease_expires_at := now_ + make_interval(secs => p_lease_seconds);
            -- app.queue._lease_if_room: a new row, or this annotator's old (expired) row of the episode taken again;
            -- nothing when the episode has no room now that it is locked, or when that row is submitted
            INSERT INTO assignments AS s (episode_id, annotator_id, state, leased_at, lease_expires_at, study_id,
                                          external_assignment_id)
            SELECT ep.id, me, 'leased', now_, lease_expires_at, NULL, p_ext
            WHERE (SELECT count(o.id) FROM assignments o
                   WHERE o.episode_id = ep.id AND o.annotator_id <> me AND o.state = 'leased'
                     AND o.lease_expires_at > now_) + ep.human_labels < p_target
            ON CONFLICT ON CONSTRAINT uq_assignments_episode_id_annotator_id DO UPDATE
                SET state = 'leased', leased_at = excluded.leased_at, lease_expires_at = excluded.lease_expires_at,
                    submitted_at = NULL, study_id = excluded.study_id,
                    external_assignment_id = excluded.external_assignment_id
                WHERE s.state <> 'submitted'
            RETURNING s.id INTO new_id;
            EXIT WHEN new_id IS NOT NULL;
            tried := tried || ep.id;  -- full after all (or our own submitted row): the next candidate
        END LOOP;
        lease_id := new_id;
    END IF;
    id := ep.id;
    dataset_id := ep.dataset_id;
    key := ep.key;
    cameras := ep.cameras;
    num_frames := ep.num_frames;
    num_steps := ep.num_steps;
    frame_width := ep.frame_width;
    frame_height := ep.frame_height;
    fps := ep.fps;
    meta := ep.meta;
    human_labels := ep.human_labels;
    status := 'leased';
    RETURN NEXT;
END $$
""".replace("@SEARCH_ALL@", _SEARCH.replace("@DATASET@", "")).replace(
    "@SEARCH_DATASET@", _SEARCH.replace("@DATASET@", " AND e.dataset_id = p_dataset_id"))


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute(NEXT)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP FUNCTION IF EXISTS lorel_next(varchar, integer, double precision, integer, varchar, "
                   "timestamptz)")
