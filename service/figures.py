"""A succeeded job's figures, drawn when first asked for.

A job writes its numbers and files (``result.json``, ``model.npz``, ``weights.npy``, the glTF
files) and reports succeeded; its figures (``result.json``'s ``figures``,
:func:`qcore.plots.figure_names`) are views of those artifacts.  They are drawn here on the first
download or listing that needs them, from the stored artifacts alone, and added to the job's
artifact folder (:meth:`service.store.BaseStore.add_artifact`), so that no job waits for
matplotlib to draw pictures nobody may look at.  Drawing is deterministic (PNGs carry no
timestamp), so two processes drawing the same figure at once store the same bytes.
"""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np

from qcore.plots import figure_names, write_figure
from qcore.shape_space import ShapeSpace

from .db import Database, Job
from .logs import bind, log_event
from .store import BaseStore

__all__ = ["job_figures", "artifact_names", "missing_figures", "draw_figures"]

log = logging.getLogger("qshape.figures")


def job_figures(job: Job) -> list[str]:
    """The figures a succeeded job has, drawn or not (those of its method)."""
    return figure_names(job.spec.get("method", ""))


def artifact_names(store: BaseStore, job: Job) -> list[str]:
    """Every artifact of a succeeded job: those stored and its figures, drawn or not."""
    return sorted(set(store.artifact_names(job.artifacts_path)) | set(job_figures(job)))


def missing_figures(store: BaseStore, job: Job, names=None) -> list[str]:
    """Those of ``names`` (default: all of the job's figures) that are not stored yet."""
    stored, figures = set(store.artifact_names(job.artifacts_path)), job_figures(job)
    return [n for n in (figures if names is None else names) if n in figures and n not in stored]


def draw_figures(db: Database, store: BaseStore, job: Job, names: list[str]) -> None:
    """Draw those of ``names`` (figures of the job) still missing from its stored ``result.json``,
    ``model.npz`` and ``weights.npy``, and add them to its artifacts.

    Run one at a time per process (:meth:`service.deps.Services.drawing`): a figure asked for by
    several requests at once is drawn once, the later ones finding it stored.  Only figures that
    ``result.json`` lists are drawn.  A job deleted meanwhile gets nothing: its artifacts are gone
    (nothing to draw from), or a figure added as the deletion ran is removed again, because the
    record goes before the files (:func:`service.retention.delete_job`) and the record is looked
    at after each figure is added.
    """
    names = missing_figures(store, job, names)
    if not names:
        return
    relative = job.artifacts_path
    try:
        with store.local_copy(f"{relative}/result.json") as path:
            result = json.loads(path.read_text())
        names = [n for n in names if n in result.get("figures", ())]  # a job of an earlier version drew its own
        space = weights = None
        if "components.png" in names:
            with store.local_copy(f"{relative}/model.npz") as path:
                space = ShapeSpace.load(path)
            with store.local_copy(f"{relative}/weights.npy") as path:
                weights = np.load(path, allow_pickle=False)
        tmp = store.temp_path(f"figures-{job.id}")  # a name the start-up clean-up knows
        tmp.mkdir()
        try:
            for name in names:
                path = write_figure(name, result, tmp, space=space, weights=weights)
                store.add_artifact(relative, name, path.read_bytes())
                if not _still_stored(db, job):
                    store.delete_job(job.id)  # what this figure may have put back under a deleted job
                    return
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    except FileNotFoundError:  # the job was deleted: nothing left to draw from, or to draw into
        return
    with bind(job_id=job.id):
        log_event(log, "figures_drawn", names=names)


def _still_stored(db: Database, job: Job) -> bool:
    """Whether the job's record still points at the attempt the figures are drawn into."""
    with db.session() as s:
        record = s.get(Job, job.id)
        return record is not None and record.artifacts_path == job.artifacts_path
