"""The run cache ``<out stem>.jsonl``: a header line ``{"run": fingerprint, "version": N}``, then one
JSON line per finished image (:class:`image_record.ImageRecord`, its ``to_json`` layout), appended
and fsync'ed by the run (the only writer).

Reading is tolerant where the truth is known and strict where it is not:

* a last line without its final newline (the run was killed while writing it) counts as done
  only when it is a complete, valid record; else it is dropped. Either way the writer repairs the
  file before appending (adds the newline, or cuts the fragment), so what was counted is what is
  kept;
* a corrupt line in the middle (not JSON, or not a valid record) is skipped with a warning naming
  the line; its image is recomputed and the line is removed when the file is repaired;
* an unreadable header, a cache of another cache version, or another fingerprint refuses the
  resume with what differs and how to start fresh (``--no-resume``) or write elsewhere (``--out``).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from bop_oneviewall.io import atomic_write_text

from ..errors import BopInputError
from .fingerprint import diff_fingerprints
from .image_record import ImageRecord, record_problem

__all__ = ["CACHE_VERSION", "CacheScan", "CacheWriter", "cache_path", "check_header", "read_cache", "record_problem"]

CACHE_VERSION = 2

_KEY_RE = re.compile(r'"scene_id":\s*(\d+),\s*"im_id":\s*(\d+)')


def cache_path(out_csv: str | os.PathLike) -> Path:
    """The cache of a run writing ``out_csv``: ``<stem>.jsonl`` beside it."""
    out_csv = Path(out_csv)
    return out_csv.with_name(out_csv.stem + ".jsonl")


@dataclass
class CacheScan:
    """What is in a cache file. ``records``: {(scene_id, im_id): ImageRecord}; ``lines``: the raw
    text of the valid records, in file order."""

    header: dict | None = None
    header_error: str | None = None
    records: dict[tuple[int, int], ImageRecord] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    corrupt: list[tuple[int, str, str]] = field(default_factory=list)  # (line, image or '?', why)
    needs_repair: bool = False


def scan_cache(path: str | os.PathLike) -> CacheScan:
    """Parse a cache file without judging its fingerprint (see the module docstring)."""
    path = Path(path)
    scan = CacheScan()
    if not path.is_file():
        return scan
    data = path.read_bytes()
    if not data.strip():
        return scan
    text = data.decode("utf-8", errors="replace")
    raw = text.split("\n")
    complete_tail = text.endswith("\n")
    if complete_tail:
        raw = raw[:-1]
    try:
        scan.header = json.loads(raw[0])
        if not isinstance(scan.header, dict):
            raise ValueError
    except ValueError:
        scan.header, scan.header_error = None, "the header line is not a JSON object"
        return scan
    if not complete_tail and len(raw) == 1:
        scan.needs_repair = True  # header without newline
    for n, line in enumerate(raw[1:], start=2):
        last = n == len(raw)
        if not line.strip():
            scan.needs_repair = True
            continue
        try:
            rec = json.loads(line)
            why = record_problem(rec)
        except ValueError:
            rec, why = None, "not valid JSON"
        if why is None:
            scan.records[(rec["scene_id"], rec["im_id"])] = ImageRecord.from_json(rec)
            scan.lines.append(line)
            if last and not complete_tail:
                scan.needs_repair = True  # complete record, newline missing: kept, newline added
            continue
        scan.needs_repair = True
        if last and not complete_tail:
            continue  # the fragment of an interrupted write: silently dropped (its image is redone)
        m = _KEY_RE.search(line)
        scan.corrupt.append((n, f"{m.group(1)}/{m.group(2)}" if m else "?", why))
    return scan


def check_header(scan: CacheScan, path: Path, fingerprint: dict) -> None:
    """Refuse a cache whose header is unreadable, of another version, or of another fingerprint."""
    how = "pass --no-resume to start fresh (this discards the images of that run) or write elsewhere with another --out"
    if scan.header_error:
        raise BopInputError(
            f"run cache: {scan.header_error}, so the settings it was made with are unknown; {how}", path, 1
        )
    version = scan.header.get("version")
    if version != CACHE_VERSION:
        raise BopInputError(
            f"run cache has version {version!r}, this run writes version {CACHE_VERSION} (its "
            f"fingerprint records more); {how}",
            path,
            1,
        )
    old = scan.header.get("run", {})
    if old != fingerprint:
        diffs = diff_fingerprints(old, fingerprint)
        shown = "; ".join(diffs[:12]) + (f"; ... and {len(diffs) - 12} more" if len(diffs) > 12 else "")
        raise BopInputError(f"run cache was made with other settings or inputs ({shown}); {how}", path)


def read_cache(path: str | os.PathLike, fingerprint: dict, log=print) -> dict[tuple[int, int], ImageRecord]:
    """Finished images of an earlier run with the same ``fingerprint`` (see the module docstring)."""
    path = Path(path)
    scan = scan_cache(path)
    if scan.header is None and scan.header_error is None:
        return {}
    check_header(scan, path, fingerprint)
    for n, image, why in scan.corrupt:
        log(f"warning: {path}:{n}: corrupt cache line skipped ({why}); image {image} will be recomputed")
    return scan.records


class CacheWriter:
    """Appends image records (one ``ImageRecord.to_json`` line each, flushed and fsync'ed).
    ``fresh``: start a new file with the header; otherwise the existing file is first repaired
    (atomically) when :func:`scan_cache` says so."""

    def __init__(self, path: str | os.PathLike, fingerprint: dict, fresh: bool):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        header = json.dumps({"run": fingerprint, "version": CACHE_VERSION})
        scan = None if fresh else scan_cache(self.path)
        if scan is None or scan.header is None:
            atomic_write_text(self.path, header + "\n")
        elif scan.needs_repair:
            atomic_write_text(self.path, "\n".join([json.dumps(scan.header)] + scan.lines) + "\n")
        self.f = open(self.path, "a")
        self.start = self.path.stat().st_size  # this writer's lines begin here

    def append(self, rec: ImageRecord) -> None:
        self.f.write(json.dumps(rec.to_json()) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    @property
    def appended(self) -> dict[tuple[int, int], ImageRecord]:
        """The complete records this writer put in the file, read back from it: on an interrupt
        that lands between an append and the caller's bookkeeping, what is on disk still counts."""
        with open(self.path, "rb") as f:
            f.seek(self.start)
            data = f.read()
        out = {}
        for line in data.decode("utf-8", errors="replace").split("\n")[:-1]:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if record_problem(rec) is None:
                out[(rec["scene_id"], rec["im_id"])] = ImageRecord.from_json(rec)
        return out

    def close(self) -> None:
        self.f.close()
