"""Messages of one fixed layout serialized many at a time: rosbags serializes, numpy refills.

When a message's strings and sequence lengths stay the same from one message to the next (the
``/vicon/`` TransformStamped of one vehicle, its truth Odometry, a ``/tf`` of one set of frames,
the setpoints of one set of vehicles), its CDR bytes are always the same bytes with the numbers
changed at the same offsets. :func:`layout_of` finds those offsets through rosbags' public API
only: it serializes the message (``Typestore.serialize_cdr``) with a distinct sentinel in every
numeric field it is given and looks each sentinel up in the bytes; then it checks itself, packing
random values and comparing them with ``serialize_cdr`` of a message holding the same values. A
:class:`Layout` then serializes K messages at once: a (K, size) byte array of the template,
every number written by one numpy scatter per field kind. Where that does not hold (a sentinel
found twice, a mismatch), :class:`Plain` serializes each message with ``serialize_cdr``, the same
bytes, slower.

A *row* holds one message's numbers in the order of the field paths (``"header.stamp.sec"``,
``"transforms.0.transform.translation.x"``: attributes and list indices); integer fields take
Python ints, floats take floats.
"""

from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np
from rosbags.typesys.store import Typestore

__all__ = ["KINDS", "Layout", "Plain", "layout_of"]

log = logging.getLogger(__name__)

KINDS = {"i4": np.dtype("<i4"), "u4": np.dtype("<u4"), "f8": np.dtype("<f8")}  # CDR little endian


def _setters(msg: Any, paths: Sequence[tuple[str, str]]) -> list[tuple[Any, str, bool]]:
    """(object, attribute, is integer) of every field path of ``msg``."""
    out = []
    for path, kind in paths:
        *parents, attr = path.split(".")
        obj = msg
        for part in parents:
            obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
        if not hasattr(obj, attr):
            raise AttributeError(f"{type(obj).__name__} has no field {attr!r} (path {path})")
        out.append((obj, attr, kind != "f8"))
    return out


class Plain:
    """Every message serialized on its own: the numbers of a row set on the template, then
    ``serialize_cdr`` (the fallback of :class:`Layout`, and its reference)."""

    def __init__(self, store: Typestore, msgtype: str, template: Any, paths: Sequence[tuple[str, str]]) -> None:
        self.msgtype = msgtype
        self.template = template
        self._ser = store.serialize_cdr
        self._set = _setters(template, paths)

    def one(self, row: Sequence[float]) -> bytes:
        for (obj, attr, is_int), v in zip(self._set, row):
            setattr(obj, attr, int(v) if is_int else float(v))
        return bytes(self._ser(self.template, self.msgtype))

    def pack(self, rows: Sequence[Sequence[float]]) -> list:
        """The CDR bytes of one message per row."""
        return [self.one(r) for r in rows]


class Layout:
    """K messages of one layout at once (module docstring): ``template`` the CDR bytes of the
    template, ``offsets[kind]`` the byte offsets and ``columns[kind]`` the row columns of every
    field of that kind."""

    def __init__(self, template: bytes, offsets: dict[str, np.ndarray], columns: dict[str, np.ndarray]) -> None:
        self.template = np.frombuffer(template, dtype=np.uint8)
        self.size = len(template)
        self._parts = [(KINDS[k], columns[k], offsets[k][:, None] + np.arange(KINDS[k].itemsize))
                       for k in offsets if len(offsets[k])]

    def pack(self, rows: Sequence[Sequence[float]]) -> list:
        """The CDR bytes of one message per row (the rows of one uint8 array)."""
        k = len(rows)
        vals = np.array(rows, dtype=np.float64).reshape(k, -1)
        buf = np.empty((k, self.size), dtype=np.uint8)
        buf[:] = self.template
        for dtype, cols, idx in self._parts:
            buf[:, idx] = np.ascontiguousarray(vals[:, cols], dtype=dtype).view(np.uint8).reshape(k, len(cols), -1)
        return list(buf)


def _sentinels(paths: Sequence[tuple[str, str]], rng: np.random.Generator) -> list[float]:
    return [float(rng.uniform(1e3, 1e6)) if kind == "f8" else int(rng.integers(2**24, 2**30))
            for _, kind in paths]


def layout_of(store: Typestore, msgtype: str, template: Any, paths: Sequence[tuple[str, str]],
              seed: int = 0x5EED) -> Layout | Plain:
    """A :class:`Layout` of ``template`` (a message of ``msgtype``) for the numeric fields
    ``paths`` ((path, kind): kind ``"i4"``, ``"u4"`` or ``"f8"``), checked against
    ``serialize_cdr``; a :class:`Plain` if the offsets cannot be found or the check fails. The
    template is the caller's to keep fixed (its strings, its sequences' lengths)."""
    plain = Plain(store, msgtype, template, paths)
    rng = np.random.default_rng(seed)
    marks = _sentinels(paths, rng)
    data = plain.one(marks)
    offsets: dict[str, list[int]] = {k: [] for k in KINDS}
    columns: dict[str, list[int]] = {k: [] for k in KINDS}
    for col, ((path, kind), mark) in enumerate(zip(paths, marks)):
        pattern = np.array([mark], dtype=KINDS[kind]).tobytes()
        at = data.find(pattern)
        if at < 0 or data.find(pattern, at + 1) >= 0:
            log.debug("%s: field %s not found once in the CDR bytes; serialized message by message", msgtype, path)
            return plain
        offsets[kind].append(at)
        columns[kind].append(col)
    lay = Layout(data, {k: np.array(v, dtype=np.int64) for k, v in offsets.items()},
                 {k: np.array(v, dtype=np.int64) for k, v in columns.items()})
    checks = [_sentinels(paths, rng) for _ in range(2)]
    if [bytes(b) for b in lay.pack(checks)] != [plain.one(r) for r in checks]:
        log.debug("%s: packed bytes differ from serialize_cdr; serialized message by message", msgtype)
        return plain
    return lay
