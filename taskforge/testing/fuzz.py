"""Mutated byte streams for fuzzing a frame parser with hypothesis (the kit's, for plugins too).

A stream is a list of *pieces* ``[bytes, packet or None]``: an encoded packet with what it
encodes, or bytes that encode nothing (noise, a damaged packet). :func:`mutate_pieces` damages
some pieces the way a bad line does (a flipped or replaced byte, an inserted, deleted or
duplicated one, a truncation, noise between packets, a packet sent twice) and sets the packet of
every piece it changed to None, so that a test can check that the parser yields exactly the
packets still intact, never a damaged one. Hypothesis is imported only when it is called.
"""

from __future__ import annotations

from typing import Any

__all__ = ["MUTATIONS", "mutate_pieces"]

#: The kinds of damage :func:`mutate_pieces` draws from.
MUTATIONS = ("flip", "replace", "insert", "delete", "dup_byte", "truncate", "noise", "dup_packet")


def mutate_pieces(draw: Any, pieces: list[list], noise: Any, *, max_rounds: int = 4,
                  max_noise: int = 40, kinds: tuple[str, ...] = MUTATIONS) -> list[list]:
    """Apply 1..``max_rounds`` mutations (drawn with ``draw`` inside an ``@st.composite``) to
    ``pieces``, in place, and return it. ``noise`` is a strategy of bytes (cut to ``max_noise``)
    for the ``noise`` mutation; ``flip`` XORs a byte with 1..255 (single bits included)."""
    from hypothesis import strategies as st

    for _ in range(draw(st.integers(1, max_rounds))):
        how = draw(st.sampled_from(kinds))
        i = draw(st.integers(0, len(pieces) - 1))
        if how == "noise":
            pieces.insert(i, [draw(noise)[:max_noise], None])
            continue
        if how == "dup_packet":
            pieces.insert(i, list(pieces[i]))
            continue
        data = bytearray(pieces[i][0])
        if not data:
            continue
        at = draw(st.integers(0, len(data) - 1))
        _damage(data, how, at, draw, st)
        if bytes(data) != pieces[i][0]:
            pieces[i] = [bytes(data), None]
    return pieces


def _damage(data: bytearray, how: str, at: int, draw: Any, st: Any) -> None:
    if how == "flip":
        data[at] ^= draw(st.integers(1, 255))
    elif how == "replace":
        data[at] = draw(st.integers(0, 255))
    elif how == "insert":
        data.insert(at, draw(st.integers(0, 255)))
    elif how == "delete":
        del data[at]
    elif how == "dup_byte":
        data.insert(at, data[at])
    elif how == "truncate":
        del data[at:]
    else:
        raise ValueError(f"unknown mutation {how!r} (known: {', '.join(MUTATIONS)})")
