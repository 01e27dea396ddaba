"""PostgreSQL: a submit in one call (lorel_submit), for the annotators' hot route.

The route's transaction took five round trips (BEGIN, sign-in with the annotator's lock, the assignment with
its episode's lock, the writes, COMMIT); a transaction and a statement cost the service 0.48 and 0.15 ms of CPU
apart from their work (benchmarks/round_trips.py). This function does the same steps in the same order inside
one statement, which is its own transaction: the annotator's row is locked first, then the episode's, and each
read after a lock is a statement of its own, so (read committed, a volatile function) it sees everything
committed before that lock was granted; the clock is read once both locks are held. It answers a status that
app.routes.tasks turns into the same answers as app.queue.submit, which stays the code for SQLite, for crowd
sessions (status 'study': the route runs its usual transaction) and for every other caller. The same API
tests run against both (tests/service/test_api.py, test_capacity.py, test_queue_counts.py).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15
"""
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

SUBMIT = """
CREATE FUNCTION lorel_submit(p_token_hash varchar, p_aid integer, p_text text, p_text_norm text,
                             p_did_nothing boolean, p_cant_tell boolean, p_target integer, p_now timestamptz)
RETURNS TABLE (status text, annotator_id integer, ann_id integer, episode_id integer, state varchar,
               ann_text text, ann_did_nothing boolean, ann_cant_tell boolean, ann_source varchar,
               ann_created_at timestamptz, time_spent_ms integer, closed boolean, ep_dataset_id integer,
               done bigint, mine bigint)
LANGUAGE plpgsql VOLATILE AS $$
DECLARE
    tok record;
    r record;
    me integer;
    now_ timestamptz;
    others bigint;
    ms integer;
BEGIN
    closed := false;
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
    SELECT s.state, s.episode_id, s.leased_at, s.lease_expires_at, e.human_labels, e.dataset_id,
           d.open_for_labelling,
           an.id AS ann_id, an.text, an.did_nothing, an.cant_tell, an.source, an.created_at,
           (SELECT count(x.id) FROM annotations x WHERE x.annotator_id = me AND x.source = 'human') AS done,
           (SELECT count(y.id) FROM annotations y JOIN episodes ye ON ye.id = y.episode_id
                JOIN datasets yd ON yd.id = ye.dataset_id
            WHERE y.annotator_id = me AND yd.open_for_labelling IS true AND ye.human_labels < p_target) AS mine
    INTO r
    FROM assignments s JOIN episodes e ON e.id = s.episode_id JOIN datasets d ON d.id = e.dataset_id
         LEFT JOIN annotations an ON an.episode_id = s.episode_id AND an.annotator_id = me
    WHERE s.id = p_aid AND s.annotator_id = me
    FOR UPDATE OF e;
    IF NOT FOUND THEN
        status := 'not_found';
        RETURN NEXT;
        RETURN;
    END IF;
    now_ := coalesce(p_now, clock_timestamp());
    episode_id := r.episode_id;
    ep_dataset_id := r.dataset_id;
    state := r.state;
    done := r.done;
    mine := r.mine;
    IF r.ann_id IS NOT NULL THEN
        ann_id := r.ann_id;
        ann_text := r.text;
        ann_did_nothing := r.did_nothing;
        ann_cant_tell := r.cant_tell;
        ann_source := r.source;
        ann_created_at := r.created_at;
        IF (r.text, r.did_nothing, r.cant_tell) = (p_text, p_did_nothing, p_cant_tell) THEN
            status := 'duplicate';
        ELSE
            status := 'changed';
        END IF;
        RETURN NEXT;
        RETURN;
    END IF;
    IF r.state <> 'leased' THEN
        status := 'not_leased';
        RETURN NEXT;
        RETURN;
    END IF;
    IF r.lease_expires_at <= now_ THEN
        SELECT count(o.id) INTO others FROM assignments o
        WHERE o.episode_id = r.episode_id AND o.annotator_id <> me AND o.state = 'leased'
          AND o.lease_expires_at > now_;
        IF r.human_labels + others >= p_target THEN
            status := 'expired_taken';
            RETURN NEXT;
            RETURN;
        END IF;
    END IF;
    IF r.human_labels >= p_target THEN
        status := 'full';
        RETURN NEXT;
        RETURN;
    END IF;
    closed := r.open_for_labelling AND r.human_labels + 1 >= p_target;
    ms := greatest(0, floor(extract(epoch FROM (now_ - r.leased_at)) * 1000))::integer;
    INSERT INTO annotations (episode_id, annotator_id, assignment_id, text, text_norm, did_nothing, cant_tell,
                             source, time_spent_ms, excluded, slot_freed, created_at)
    VALUES (r.episode_id, me, p_aid, p_text, p_text_norm, p_did_nothing, p_cant_tell, 'human', ms, false, false,
            now_)
    RETURNING annotations.id INTO ann_id;
    UPDATE assignments SET state = 'submitted', submitted_at = now_ WHERE assignments.id = p_aid;
    UPDATE episodes SET human_labels = episodes.human_labels + 1 WHERE episodes.id = r.episode_id;
    ann_text := p_text;
    ann_did_nothing := p_did_nothing;
    ann_cant_tell := p_cant_tell;
    ann_source := 'human';
    ann_created_at := now_;
    time_spent_ms := ms;
    done := r.done + 1;
    mine := r.mine + (CASE WHEN r.open_for_labelling AND r.human_labels + 1 < p_target THEN 1 ELSE 0 END);
    status := 'stored';
    RETURN NEXT;
END $$
"""


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute(SUBMIT)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP FUNCTION IF EXISTS lorel_submit(varchar, integer, text, text, boolean, boolean, integer, "
                   "timestamptz)")
