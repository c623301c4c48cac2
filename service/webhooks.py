"""The API's side of webhooks (worker/webhooks.py has the rest): a submitted `webhook` URL
checked (422 `webhook-refused` naming the field and saying how to allow it), and the
process's `Deliverer`, whose bodies are this API's job view."""

from __future__ import annotations

from typing import Any

from worker.settings import Settings
from worker.store import JobStore
from worker.webhooks import Deliverer, WebhookRefused, check_url, register, webhook_view

from .problems import Problem
from .views import job_view

__all__ = ["register", "render", "require_webhook", "start_deliverer", "webhook_view"]

SLUG = "webhook-refused"


def require_webhook(settings: Settings, url: str | None) -> str | None:
    """The submitted webhook URL, stripped, once checked (None when none was given); the
    422 `webhook-refused` problem when this service may not call it. Resolves the host:
    call it from a worker thread."""
    if url is None or not url.strip():
        return None
    try:
        return check_url(url, settings).url
    except WebhookRefused as exc:
        raise Problem(422, str(exc), slug=SLUG, title="Webhook refused",
                      errors=[{"field": "webhook", "message": str(exc)}]) from None


def render(record: dict[str, Any]) -> dict[str, Any]:
    """A delivery's body: the job as `GET /v1/jobs/{id}` shows it."""
    return job_view(record, None)


def start_deliverer(store: JobStore, settings: Settings) -> Deliverer:
    """This API process's webhook deliverer, started."""
    return Deliverer(store, settings, render).start()
