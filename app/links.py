"""URLs the service hands out (sign-in links, crowd study links); used by the admin routes and the CLI."""

from __future__ import annotations


def sign_in_url(settings, role: str, token: str) -> str:
    # The token travels in the URL fragment, which browsers never send to the server or to logs.
    return f"{settings.base_url()}/{'admin' if role == 'admin' else 'annotate'}#token={token}"


def study_link(settings, platform: str, key: str) -> str:
    base = f"{settings.base_url()}/annotate?study={key}"
    if platform == "mturk":
        return base  # MTurk appends workerId, assignmentId, hitId, turkSubmitTo to an ExternalQuestion URL
    if platform == "prolific":
        return base + "&PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
    return base + "&workerId=WORKER_ID&assignmentId=ASSIGNMENT_ID&returnUrl=RETURN_URL"
