"""What the robots send each other, and how it is put on the wire.

A :class:`Message` is the header's length (uint32), the residual (float64), a small JSON header
(sender, sample, round, phase, array shapes), then the arrays' float64 bytes, all little-endian.
The residual travels as 8 bytes, not as text, so that a message's size does not depend on its
digits (the byte counts of a run are then the same whatever the floating-point noise). Decoding
is bounded and checks every shape: a message from the network is data, never code (no pickle).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidInputError

MAX_MESSAGE_BYTES = 1 << 22
"""The largest message accepted from a transport (4 MiB)."""
_HEADER = struct.Struct("<Id")  # the JSON header's length, the residual


@dataclass(frozen=True)
class Message:
    """One robot's message of one phase of one round.

    Attributes
    ----------
    sender : int
        The robot that sent it.
    sample : int
        The closed loop's sample index k.
    round : int
        The coordination round within the sample.
    phase : str
        ``"plan"`` (Jacobi / Gauss–Seidel: the sender's plan), ``"share"`` (ADMM: its copies'
        values for their owners) or ``"consensus"`` (ADMM: the owner's averaged plan).
    residual : float
        The sender's own convergence measure after this phase.
    arrays : dict of str to array
        World-frame data: ``path`` (Np, 2) predicted positions, ``inputs`` (Nc, nu) a plan,
        ``to<j>`` (Nc, nu) a value for robot j.
    """

    sender: int
    sample: int
    round: int
    phase: str
    residual: float = 0.0
    arrays: dict = field(default_factory=dict)

    def for_recipient(self, robot: int) -> Message:
        """The part of the message robot ``robot`` gets (a share message carries one value per owner)."""
        if self.phase != "share":
            return self
        key = f"to{robot}"
        return Message(self.sender, self.sample, self.round, self.phase, self.residual,
                       {key: self.arrays[key]} if key in self.arrays else {})

    def encode(self) -> bytes:
        """The bytes sent on the wire."""
        arrays = {k: np.ascontiguousarray(v, dtype="<f8") for k, v in self.arrays.items()}
        header = json.dumps({"sender": self.sender, "sample": self.sample, "round": self.round, "phase": self.phase,
                             "arrays": [[k, list(a.shape)] for k, a in arrays.items()]}).encode()
        return _HEADER.pack(len(header), float(self.residual)) + header + b"".join(a.tobytes() for a in arrays.values())

    @classmethod
    def decode(cls, data: bytes) -> Message:
        """A message from bytes; an :class:`~relaxmpc.InvalidInputError` naming what is wrong
        otherwise."""
        data = bytes(data)
        if len(data) > MAX_MESSAGE_BYTES or len(data) < _HEADER.size:
            raise InvalidInputError("message", f"has {len(data)} bytes (at most {MAX_MESSAGE_BYTES})")
        n, residual = _HEADER.unpack_from(data)
        if n > len(data) - _HEADER.size:
            raise InvalidInputError("message", "header longer than the message")
        try:
            head = json.loads(data[_HEADER.size:_HEADER.size + n])
            sender, sample, round_ = int(head["sender"]), int(head["sample"]), int(head["round"])
            phase, shapes = str(head["phase"]), head["arrays"]
        except (ValueError, KeyError, TypeError):
            raise InvalidInputError("message", "unreadable header") from None
        arrays, offset = {}, _HEADER.size + n
        for entry in shapes:
            try:
                name, shape = str(entry[0]), tuple(int(s) for s in entry[1])
            except (ValueError, TypeError, IndexError):
                raise InvalidInputError("message", "unreadable array entry") from None
            if any(s < 0 for s in shape):
                raise InvalidInputError(f"message.{name}", "negative shape")
            size = int(np.prod(shape, dtype=np.int64)) * 8
            if offset + size > len(data):
                raise InvalidInputError(f"message.{name}", "shorter than its shape")
            arrays[name] = np.frombuffer(data, dtype="<f8", count=size // 8, offset=offset).reshape(shape).copy()
            offset += size
        if offset != len(data):
            raise InvalidInputError("message", "trailing bytes")
        return cls(sender, sample, round_, phase, residual, arrays)
