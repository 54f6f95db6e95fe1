"""The bag file being written, in the recording process: rosbags' ``Writer`` and a flusher.

:class:`BagWriter` opens the rosbag2 directory (bag format version 8, MCAP storage, zstd
chunks) with rosbags' ``Writer`` (``set_compression``, ``set_custom_data``, ``open``,
``add_connection``, ``write``, ``close``), declares every topic of the run
(:func:`hil.record.messages.topics_of`) and hands the connections and ``Writer.write`` to
:class:`hil.record.encode.Encoder`, which fills, serializes and writes the messages. Records
(checked and copied by the recorder) wait, and are written ``BATCH`` at a time (:meth:`drain`),
with the poses the run read (``reads``) and what the backend's arrivals tap (``tap``) has by
then: the messages of one layout are then made and serialized together with numpy
(:mod:`hil.record.batches`, :mod:`hil.record.layout`). A record call does little more than
keep its arrays: it runs between two ticks of physics and solvers, whose work has emptied the
CPU's caches, where the same few functions over many records at once stay in them.
Every call is made under ``lock``.

Crash safety: every ``flush_interval_s`` of wall time a flusher thread asks for a flush, and the
next record (in the recording thread, where the queue is written anyway) writes the queue, closes
the pending MCAP chunk and hands it to the operating system; the flusher then syncs the file
(``fsync``: a power cut) and, if no record came for a whole interval, flushes itself. So a process killed
outright (SIGKILL) loses at most about one interval, and ``read_bag(path, recover=True)`` reads
the rest (the ``mcap`` package's StreamReader). Closing the chunk is the one thing ``Writer``
has no method for: it calls ``close_chunk()`` of the writer's MCAP storage (``Writer.storage``)
and flushes that storage's file, tested with the rosbags versions ``pyproject.toml`` allows; on
another rosbags without them, chunks close every 1 MiB as rosbags does and a warning says so.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

from hil.record import messages as M
from hil.record.contents import BagError
from hil.record.encode import Encoder
from hil.record.samples import MocapBlock, MocapSelection
from hil.record.scene import Scene, scene_markers, targets_of_bins

__all__ = ["BATCH", "BagWriter", "WriterConfig"]

log = logging.getLogger(__name__)

BATCH = 512  # records before the queue is written (about 1,500 messages in C)


@dataclass(frozen=True)
class WriterConfig:
    """What opening a bag needs: its ``path`` (must not exist), the vehicles, whether truth
    topics are declared (``simulated``), the ``.msg`` definitions, ``custom`` key-values for
    ``metadata.yaml``, the ``/run/info`` fields and their stamp ``info_ns``, the flush interval
    (s, wall time), the scene drawn on ``/scene`` and the bag's time origin."""

    path: Path
    names: tuple[str, ...]
    simulated: bool
    defs: dict[str, str]
    custom: dict[str, str]
    info: dict[str, Any]
    info_ns: int
    flush_interval_s: float
    scene: Scene | None = None
    origin_ns: int = 0  # bag ns of fleet-clock t = 0


class BagWriter:
    """The open bag (see the module docstring); ``enc`` fills its messages."""

    def __init__(self, cfg: WriterConfig, lock: threading.RLock) -> None:
        self.cfg = cfg
        self.lock = lock
        self.store = M.make_typestore(cfg.defs)
        self._flushed = 0  # messages written when the last flush was made
        self._queue: list[tuple[int, Callable[..., None], tuple]] = []  # (sequence base, write, args)
        self._records = 0  # records since the queue was last written
        self.tap: Callable[[], Any] | None = None  # a backend's motion-capture arrivals, taken at every drain
        self.reads: list[tuple[int, float | None, Any]] = []  # (seq, clock s, PoseSnapshot): BagRecorder.note_read
        self.error: Exception | None = None  # what the flusher thread failed with
        self.flush_due = False  # set by the flusher thread: the next record flushes
        self._synced = True  # the file was fsync'ed since the last flush
        self._sync_lock = threading.Lock()  # fsync and close of the file
        self.writer = Writer(cfg.path, version=M.BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in cfg.custom.items():
            self.writer.set_custom_data(key, value)
        self.writer.open()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        try:
            self.conns = {}
            for topic, msgtype in M.topics_of(cfg.names, cfg.simulated):
                msgdef, rihs = M.full_msgdef(self.store, msgtype, cfg.defs.get(msgtype))
                self.conns[topic] = self.writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs)
            self.enc = Encoder(self.store, cfg.names, self.conns, self.writer.write,
                               MocapSelection(len(cfg.names), cfg.origin_ns, str(cfg.path)))
            self.scene = cfg.scene
            self.targets = None if cfg.scene is None else cfg.scene.goals
            self.enc.run_info(cfg.info_ns, cfg.info)
            self.write_scene(cfg.info_ns)
            self.flush()
        except BaseException:
            self.writer.abort()
            raise
        self._flusher = threading.Thread(target=self._flush_loop, name=f"bag flusher {cfg.path.name}", daemon=True)
        self._flusher.start()

    @property
    def count(self) -> int:
        """Messages written so far (call under ``lock``: the queue is written first)."""
        self.drain()
        return self.enc.count

    def add(self, write: Callable[..., None], args: tuple) -> None:
        """Queue the record ``write(*args)``, made when the queue is written (call under
        ``lock``); ``BATCH`` records are written at a time."""
        self._queue.append((self.enc.reserve(), write, args))
        self._recorded()

    def tick(self, queue: Callable[..., None], args: tuple) -> None:
        """The tick record ``queue(seq, *args)`` (a :class:`hil.record.batches.TickQueue`
        method: it keeps the arrays), made now (call under ``lock``)."""
        queue(self.enc.reserve(), *args)
        self._recorded()

    def _recorded(self) -> None:
        self._records += 1
        if self.flush_due:
            self.flush(sync=False)
        elif self._records >= BATCH:
            self.drain()

    def drain(self, pull: bool = True) -> None:
        """Write every queued record (call under ``lock``); with ``pull`` (only in the recording
        thread: the backend's), what the arrivals tap has first."""
        queue, self._queue = self._queue, []
        enc = self.enc
        if pull and self.reads:
            self._reads()
        if pull and self.tap is not None:
            a = self.tap()
            if a is not None and len(a.vehicle):
                k = len(a.vehicle)
                enc.ticks.mocap(enc.reserve(), MocapBlock(np.asarray(a.vehicle, dtype=np.int64), a.capture_times,
                                                          a.arrival_times, np.ones(k, dtype=bool), a.positions,
                                                          a.quaternions))
        for seq, write, args in queue:
            enc.resume(seq)
            write(*args)
        self._records = 0
        enc.emit()

    def _reads(self) -> None:
        """The poses the run read, as record_mocap(snapshot) records them: on /tf (on /vicon/
        too without a tap)."""
        reads, self.reads = self.reads, []
        ticks, origin, n = self.enc.ticks, self.cfg.origin_ns, len(self.cfg.names)
        every = np.arange(n, dtype=np.int64)
        for seq, t, s in reads:
            if len(s.valid) != n:
                raise BagError(f"{self.cfg.path}: a read of {len(s.valid)} vehicles; the bag records {n}")
            caps = s.capture_times
            if t is None:  # no clock: when the newest of them was captured
                t = float(np.max(caps[s.valid & np.isfinite(caps)], initial=0.0))
            ticks.mocap(seq, MocapBlock(every, caps, s.arrival_times, s.valid, s.positions,
                                                       s.quaternions, origin + round(t * 1e9), False, self.tap is None))

    def write_scene(self, ns: int) -> None:
        """The scene with the current targets on ``/scene`` (nothing without a scene)."""
        if self.scene is None:
            return
        self.enc.put(M.TOPIC_SCENE, ns, scene_markers(self.store, self.scene, self.enc.header(ns), self.targets),
                 M.T_MARKERS)

    def new_targets(self, ns: int, target_bins: Any) -> None:
        """PSG chose ``target_bins`` (one per vehicle): the scene again if its targets changed."""
        sc = self.scene
        if sc is None or not len(sc.bins_lo) or len(target_bins) != len(sc.names):
            return
        targets = targets_of_bins(sc, target_bins)
        if self.targets is not None and self.targets.shape == targets.shape and \
                ((self.targets == targets) | (np.isnan(self.targets) & np.isnan(targets))).all():
            return  # the scene has not changed
        self.targets = targets
        self.write_scene(ns)

    def flush(self, sync: bool = True, pull: bool = True) -> None:
        """Write the queue (:meth:`drain`), close the pending chunk and hand it to the operating
        system; with ``sync``, to the disk too (call under ``lock``)."""
        self.flush_due = False
        self.drain(pull)
        storage = getattr(self.writer, "storage", None)
        close_chunk = getattr(storage, "close_chunk", None)
        if close_chunk is None:  # pragma: no cover - another rosbags: chunks close every 1 MiB
            log.warning("bag %s: this rosbags has no MCAP close_chunk(); chunks close every 1 MiB", self.cfg.path)
            return
        if self.enc.count != self._flushed:
            close_chunk()
            self._flushed = self.enc.count
            storage.bio.flush()
            self._synced = False
        if sync:
            self._sync()

    def _sync(self) -> None:
        with self._sync_lock:
            storage = self.writer.storage
            if storage is not None and not self._synced:
                self._synced = True
                os.fsync(storage.bio.fileno())

    def _flush_loop(self) -> None:
        interval = self.cfg.flush_interval_s
        while not self._stop.wait(interval):
            try:
                if self.flush_due:  # no record for a whole interval: flush here
                    with self.lock:
                        if self._stop.is_set():
                            return
                        self.flush(sync=False, pull=False)
                self._sync()  # outside the lock: the recording goes on meanwhile
            except Exception as err:  # the next record or the close reports it
                log.exception("bag %s: flush failed", self.cfg.path)
                self.error = err
                return
            if self._records or self.enc.count != self._flushed:
                self.flush_due = True

    def close(self, outcome: str, detail: str, ns: int | None) -> None:
        """``/run/end`` at ``ns`` (not before the last message), then the summary, the footer
        and ``metadata.yaml`` (call under ``lock``)."""
        self._stop.set()  # the flusher stops: it checks under the lock
        try:
            self.drain()
            last = max(self.enc.last_ns, self.cfg.info_ns)
            end = max(last, ns) if ns is not None else last
            self.enc.resume(self.enc.reserve())
            self.enc.run_end(end, outcome, detail)
            self.enc.emit()
        finally:
            with self._sync_lock:
                self.writer.close()

    def abort(self) -> None:
        """Stop the flusher and close the file as it is (after a failure)."""
        self._stop.set()
        with self._sync_lock:
            self.writer.abort()
