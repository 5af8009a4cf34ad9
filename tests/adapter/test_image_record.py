"""The typed boundaries of a run: the image record (``integrity.image_record.ImageRecord``) reads
back from the cache's JSON exactly as it was written, for today's layout and an older one; the
worker's answers and the engines' outcomes are typed (``engine.worker``), the skip class of an
image that failed on every try comes from its SkipReason."""

from __future__ import annotations

import dataclasses
import json
import pickle

import pytest

from bop_toolkit_adapter.engine import InProcessEngine, WorkerFailure, WorkerResult
from bop_toolkit_adapter.engine.book import Book, EngineSummary
from bop_toolkit_adapter.engine.worker import FAILED_PREFIX, ImageWorker, WorkerError, WorkerSpec
from bop_toolkit_adapter.integrity.image_record import ImageRecord, record_problem
from bop_toolkit_adapter.integrity.runcache import CacheWriter, read_cache
from bop_toolkit_adapter.integrity.skips import SkipReason
from bop_toolkit_adapter.run.records import records_to_estimates, skip_counts

R9 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]

#: a record as process_image writes it today (key order included)
NEW = {
    "scene_id": 1,
    "im_id": 4,
    "time": 0.75,
    "estimates": [
        {
            "obj_id": 2,
            "rank": 0,
            "score": 0.5,
            "det_score": 0.8,
            "pose_score": 0.97,
            "R": R9,
            "t": [1.0, -2.0, 400.0],
            "wall_s": 0.5,
            "timings": {"refinement": 0.25},
            "n_hypotheses": 80,
        }
    ],
    "skips": [
        {"obj_id": 3, "rank": 0, "score": 0.4, "reason": "det.json:1: entry 2: empty mask", "class": "empty mask"}
    ],
    "pruned": [{"obj_id": 2, "rank": 1, "score": 0.1, "bound": 0.001, "kept_min": 0.5}],
    "inputs": {"rgb": "ab" * 32, "depth": "cd" * 32},
}

#: a record of a version-2 cache written before pruning and typed skips: no ``pruned``, no skip
#: ``class``, no det_score / pose_score / n_hypotheses, and a key this code does not know
OLD = {
    "scene_id": 1,
    "im_id": 5,
    "time": 0.25,
    "estimates": [
        {"obj_id": 2, "rank": 0, "score": 0.125, "R": R9, "t": [0.0, 0.0, 500.0], "wall_s": 0.25, "timings": {}}
    ],
    "skips": [{"obj_id": 1, "rank": 0, "score": 0.3, "reason": "no valid depth in the mask"}],
    "inputs": {"rgb": "ef" * 32},
    "note": "kept as it was",
}


@pytest.mark.parametrize("layout", [NEW, OLD], ids=["today", "old"])
def test_a_cache_record_round_trips_exactly(layout):
    rec = ImageRecord.from_json(json.loads(json.dumps(layout)))
    assert json.dumps(rec.to_json()) == json.dumps(layout)  # same keys, order and values
    assert ImageRecord.from_json(rec.to_json()) == rec
    assert pickle.loads(pickle.dumps(rec)) == rec  # records cross process pipes and Ray


def test_old_layout_fields_and_what_is_written_from_it():
    old = ImageRecord.from_json(OLD)
    assert (old.key, old.time_s, old.pruned, old.extra) == ((1, 5), 0.25, None, {"note": "kept as it was"})
    (est,) = records_to_estimates({old.key: old})
    assert (est.scene_id, est.im_id, est.obj_id, est.score, est.time) == (1, 5, 2, 0.125, 0.25)
    assert est.t.tolist() == [0.0, 0.0, 500.0] and est.R.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    # the skip without a class is classified from its message, as before
    assert skip_counts(old.image_skips()) == {"no valid depth": 1}
    assert old.typed_skips()[0].reason is SkipReason.NO_VALID_DEPTH and old.image_skips()[0]["im_id"] == 5


def test_the_record_is_frozen_and_a_bad_one_is_refused():
    rec = ImageRecord.from_json(NEW)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.time_s = 1.0
    assert isinstance(rec.estimates, tuple) and isinstance(rec.skips, tuple)
    bad = {**NEW, "estimates": [{**NEW["estimates"][0], "t": [0.0, float("nan"), 1.0]}]}
    assert record_problem(bad) == "an estimate has a bad pose or score"
    with pytest.raises(ValueError, match="not an image record: an estimate has a bad pose or score"):
        ImageRecord.from_json(bad)
    with pytest.raises(ValueError, match="'pruned' is not a list"):
        ImageRecord.from_json({**NEW, "pruned": 3})


def test_the_cache_writes_and_reads_records(tmp_path):
    path = tmp_path / "x_syn-test.jsonl"
    fp = {"mode": "fake"}
    w = CacheWriter(path, fp, fresh=True)
    for layout in (NEW, OLD):
        w.append(ImageRecord.from_json(layout))
    w.close()
    lines = path.read_text().splitlines()
    assert lines[1:] == [json.dumps(NEW), json.dumps(OLD)]  # the bytes of the cache are the JSON layout's
    back = read_cache(path, fp)
    assert back == {(1, 4): ImageRecord.from_json(NEW), (1, 5): ImageRecord.from_json(OLD)}
    assert w.appended == back


def test_worker_failure_is_typed_and_its_class_is_its_reason():
    fail = WorkerFailure((2, 7), 3, "worker 1 (pid 9) died (killed by SIGKILL) while on it")
    rec = fail.record()
    assert (rec.key, rec.failed, rec.estimates, rec.time_s) == ((2, 7), True, (), 0.0)
    (skip,) = rec.skips
    assert skip["class"] == SkipReason.WORKER_FAILURE.value and skip["obj_id"] is None
    assert skip["reason"] == f"{FAILED_PREFIX}3 tries; last: worker 1 (pid 9) died (killed by SIGKILL) while on it"
    # another reason is carried as given, whatever the message says
    other = WorkerFailure((2, 7), 1, "worker failure: no mask", reason=SkipReason.ESTIMATION_FAILED).record()
    assert skip_counts(other.image_skips()) == {"estimation failed": 1}


def test_the_book_yields_each_image_once_and_a_failure_after_the_last_try():
    summary = EngineSummary("test", 1, 1)
    book = Book([((1, 0), []), ((1, 1), [])], summary, max_tries=2, log=lambda *a: None)
    done = WorkerResult((1, 0), ImageRecord(1, 0), {})
    assert book.finished(done) == [done] and book.finished(done) == []
    assert book.failed_try((1, 1), [], "ValueError: x") == [] and summary.retried == 1
    (out,) = book.failed_try((1, 1), [], "ValueError: y")
    assert out == WorkerFailure((1, 1), 2, "ValueError: y") and summary.failed == 1 and book.complete


def _process(dataset, scene_id, im_id, dets, references, estimator, seed):
    if im_id == 1:
        raise ValueError("this image breaks")
    return {"scene_id": scene_id, "im_id": im_id, "time": 0.5, "estimates": [], "skips": []}  # older code: a dict


def test_safe_call_and_the_in_process_engine_answer_typed():
    spec = WorkerSpec(None, None, object(), _process, threads=None, paths=["."])  # threads: leave torch's
    worker = ImageWorker(spec, check=False)
    ok, err = worker.safe_call((1, 0), []), worker.safe_call((1, 1), [])
    assert isinstance(ok, WorkerResult) and ok.record == ImageRecord(1, 0, 0.5, pruned=None)
    assert set(ok.memory_mb) == {"rss_mb", "peak_rss_mb"}
    assert (
        isinstance(err, WorkerError) and err.message == "ValueError: this image breaks" and "Traceback" in err.traceback
    )
    engine = InProcessEngine(threads=None, max_tries=2, log=lambda *a: None)
    outs = list(engine.imap(spec, [((1, 0), []), ((1, 1), [])]))
    assert [type(o) for o in outs] == [WorkerResult, WorkerFailure]
    assert outs[1] == WorkerFailure((1, 1), 2, "ValueError: this image breaks")
    assert engine.summary.failed == 1 and engine.summary.retried == 1
