"""What the API tests share: settings of a small embedded service, and helpers for uploads and
error answers (the fixtures built on them are in conftest.py)."""

from __future__ import annotations

from sqlalchemy import func, select

from service.db import Dataset
from service.settings import Settings

MiB = 1 << 20


LIMITS = {"max_frames": 200, "max_vertices": 20_000, "max_members": 40, "max_total_bytes": 16 * MiB, "max_member_ratio": 50.0}


def _settings(tmp, **kw) -> Settings:
    base = dict(data_dir=tmp, max_upload_bytes=4 * MiB, read_limits=LIMITS, lease_seconds=5, progress_interval=0.0,
                auth_cache_seconds=0.0)
    base.update(kw)
    return Settings(**base)


def upload(client, name, data, **kw):
    return client.post("/v1/datasets", files={"file": (name, data)}, **kw)


def counts(svc):
    """(dataset rows, files under datasets/, entries under tmp/): all unchanged by a rejected upload."""
    with svc.db.session() as s:
        rows = s.execute(select(func.count()).select_from(Dataset)).scalar_one()
    root = svc.store.root
    return rows, len(list((root / "datasets").iterdir())), len(list((root / "tmp").iterdir()))


def error_fields(r) -> list[str]:
    return [e["field"] for e in r.json()["errors"]]
