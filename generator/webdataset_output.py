"""``--output-format webdataset``: finished object folders packed into tar shards of ``shard_size`` objects.

Objects are built exactly as for the folder output, but into ``<root>/.staging/`` (the pipeline's own
``.tmp``-then-rename there), and each finished one is listed in ``.staging/staged.jsonl``. When
``shard_size`` objects are staged (and once more at the end of the run, for the rest) the parent process
packs them into the next ``<root>/shards/shard-NNNNNN.tar`` (``core/shards.py``: written as ``.partial``,
fsynced, renamed), then appends their manifest records (one write, each record naming the shard), then
removes their staged folders.

Kill safety, step by step: a killed run leaves staged folders (complete, listed in ``staged.jsonl``), maybe a
``.partial`` shard, maybe a shard that no manifest record names yet. A resumed run removes the ``.partial``
files and the unnamed shards, keeps the listed staged objects (they go into its first shard, none is
rebuilt) and drops staged objects the manifest already lists. A manifest record is appended only after its
shard is in place, so every listed object is whole. Shards of a resumed run may hold fewer than
``shard_size`` objects; shard numbers continue after the highest one the manifest names.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from polysense.core import atomic_write, shards
from polysense.core import dataset_format as fmt

STAGING_DIR = ".staging"
_SHARD_RE = re.compile(r"shard-(\d+)\.tar")


class ShardWriter:
    """Stages finished objects and packs them into shards; the run loop's only writer of shard records."""

    def __init__(self, root: Path, shard_size: int, overwrite: bool = False) -> None:
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {shard_size}")
        self.root, self.shard_size = Path(root), int(shard_size)
        self.staging = self.root / STAGING_DIR
        if overwrite:
            shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.staging / ".tmp", ignore_errors=True)  # the pipeline's unfinished folders
        named = {p.name for p, _ in fmt.list_shards(self.root)}
        named |= {Path(r["shard"]).name for r in fmt.read_jsonl(self.root / "manifest.jsonl") if "shard" in r}
        shard_dir = self.root / shards.SHARD_DIR
        for p in shard_dir.glob("*") if shard_dir.is_dir() else []:
            if p.name.endswith(".partial") or (_SHARD_RE.fullmatch(p.name) and p.name not in named):
                p.unlink()  # a half-written shard, or one written but never listed: its objects are staged
        numbers = [int(m.group(1)) for m in map(_SHARD_RE.fullmatch, named) if m]
        self.next_index = max(numbers, default=-1) + 1
        listed = fmt.finished_uids(self.root) if not overwrite else set()
        self.pending: dict[str, dict] = {}
        for rec in fmt.read_jsonl(self.staging / "staged.jsonl"):
            uid = rec.get("uid") if isinstance(rec, dict) else None
            if isinstance(uid, str) and uid not in listed and (self.staging / uid / "meta.json").is_file():
                self.pending[uid] = rec
        for p in self.staging.iterdir():  # staged folders of objects already in a shard, or never listed
            if p.is_dir() and p.name not in self.pending:
                shutil.rmtree(p, ignore_errors=True)
        self._rewrite_staged()

    def staged_uids(self) -> set[str]:
        """Objects finished and waiting for a shard (a resumed run does not rebuild them)."""
        return set(self.pending)

    def add(self, record: dict) -> None:
        """One finished object (its folder is ``staging/<uid>``, its record the pipeline's manifest record)."""
        self.pending.pop(record["uid"], None)
        self.pending[record["uid"]] = record
        fmt.append_jsonl(self.staging / "staged.jsonl", record)
        if len(self.pending) >= self.shard_size:
            self.flush()

    def flush(self) -> str | None:
        """Pack every staged object into the next shard; returns its path relative to the root (None: none)."""
        if not self.pending:
            return None
        rel = shards.shard_name(self.next_index)
        uids = list(self.pending)
        shards.write_shard(self.root / rel, [(uid, self.staging / uid) for uid in uids])
        records = [{**{k: v for k, v in self.pending[uid].items() if k != "dir"}, "shard": rel} for uid in uids]
        fmt.append_jsonl(self.root / "manifest.jsonl", records)
        self.next_index += 1
        for uid in uids:
            shutil.rmtree(self.staging / uid, ignore_errors=True)
        self.pending.clear()
        self._rewrite_staged()
        return rel

    def close(self) -> None:
        """Pack what is left and remove the staging folder."""
        self.flush()
        shutil.rmtree(self.staging, ignore_errors=True)

    def _rewrite_staged(self) -> None:
        lines = "".join(json.dumps(r) + "\n" for r in self.pending.values())
        atomic_write.write_text_atomic(self.staging / "staged.jsonl", lines, fsync=True)
