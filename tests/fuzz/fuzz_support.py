"""Shared machinery of the fuzz suite: the two Hypothesis profiles, the error contract, byte mutations.

Profiles (``POLYSENSE_FUZZ``): ``quick`` (default; what ``make test`` runs, a few thousand cases) and ``long``
(``make fuzz``, over 100,000). Both are deterministic (``derandomize=True``: the cases are a function of the
test's source, no example database), so a rerun runs the same cases and finds the same failures.

The contract every case is held to (:func:`run_reader`):

* the reader returns a result that its test's ``validate`` accepts (right shapes, no NaN, equal to an
  independent decode where one exists), or raises :class:`polysense.core.errors.InputError` whose message
  names the file and says what is wrong;
* never any other exception type;
* never longer than :data:`CASE_TIME_LIMIT_S` (a ``SIGALRM`` timer raises :class:`CaseTimeout`, a
  ``BaseException`` so that a reader's ``except Exception`` cannot swallow it);
* never a peak resident memory more than :data:`RSS_CAP_MB` above what the case started with (the kernel's
  per-process high-water mark, reset before each case: a file that declares 10^7 faces or a 10^9-byte header in
  a few hundred bytes must be rejected before anything that size is allocated).
"""

from __future__ import annotations

import contextlib
import os
import re
import resource
import signal
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, event, settings
from hypothesis import strategies as st

from polysense.core.errors import InputError

PROFILE = os.environ.get("POLYSENSE_FUZZ", "quick")
if PROFILE not in ("quick", "long"):
    raise ValueError(f"POLYSENSE_FUZZ={PROFILE!r}: expected 'quick' or 'long'")

#: Wall-clock limit per case, seconds (a shared 2-core machine: generous; a hang is minutes, not seconds).
CASE_TIME_LIMIT_S = 20.0
#: Largest rise of resident memory within one case, MiB (every seed is a few KiB: a correct reader stays far below).
RSS_CAP_MB = 256

_COMMON = dict(
    derandomize=True,
    database=None,
    deadline=None,  # the SIGALRM limit above is the per-case time limit; timing noise must not fail a case
    print_blob=True,
    phases=(Phase.explicit, Phase.reuse, Phase.generate, Phase.target, Phase.shrink),  # no slow "explain" phase
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
settings.register_profile("polysense-quick", **_COMMON)
settings.register_profile("polysense-long", **_COMMON)


def fuzz_settings(quick: int, long: int) -> settings:
    """Hypothesis settings for one fuzz test: ``quick`` cases under the quick profile, ``long`` under long."""
    return settings(settings.get_profile(f"polysense-{PROFILE}"), max_examples=quick if PROFILE == "quick" else long)


# --- the contract -------------------------------------------------------------------------------------


class CaseTimeout(BaseException):
    """A case ran past CASE_TIME_LIMIT_S (BaseException: a reader's ``except Exception`` must not eat it)."""


class ContractViolation(AssertionError):
    """A reader broke the error contract (see the module docstring)."""


@contextlib.contextmanager
def time_limit(seconds: float = CASE_TIME_LIMIT_S):
    def on_alarm(signum, frame):
        raise CaseTimeout(f"case ran past {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0  # kB
    raise KeyError(field)


class _CasePeak:
    """Peak resident memory of one case: the kernel's high-water mark (VmHWM), reset before the case by
    writing 5 to /proc/self/clear_refs. Where that is not allowed: the process's ru_maxrss since fuzzing began."""

    def __init__(self) -> None:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.start, self.per_case = _status_mb("VmRSS"), True
        except OSError:
            global _RSS_BASELINE_MB
            if _RSS_BASELINE_MB is None:
                _RSS_BASELINE_MB = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            self.start, self.per_case = _RSS_BASELINE_MB, False

    def rise_mb(self) -> float:
        peak = _status_mb("VmHWM") if self.per_case else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return peak - self.start


_RSS_BASELINE_MB: float | None = None


def check_memory(peak: _CasePeak) -> None:
    """Fail when the case raised resident memory more than RSS_CAP_MB above what it started with."""
    rise = peak.rise_mb()
    if rise > RSS_CAP_MB:
        raise ContractViolation(f"the case raised resident memory by {rise:.0f} MiB (cap {RSS_CAP_MB} MiB)")


def check_input_error(exc: ValueError, names: Sequence[str | os.PathLike]) -> None:
    """The message starts with (or contains) one of ``names`` and says something after it."""
    msg = str(exc)
    hits = [os.fspath(n) for n in names if os.fspath(n) in msg]
    if not hits:
        raise ContractViolation(f"InputError does not name the file ({[os.fspath(n) for n in names]}): {msg!r}")
    rest = msg.split(max(hits, key=len), 1)[1].strip(" :")
    if len(rest) < 5:
        raise ContractViolation(f"InputError names the file but not the problem: {msg!r}")
    event("InputError: " + re.sub(r"[0-9]+", "N", re.split(r"[('\"\[{]", rest)[0])[:60].strip(" :,"))


#: POLYSENSE_FUZZ_ACCEPT_VALUEERROR=1 also accepts a plain ValueError naming the file: how docs/reliability.md
#: separates, on the code before InputError existed, real failures from the change of exception type alone.
_ACCEPTED = (ValueError,) if os.environ.get("POLYSENSE_FUZZ_ACCEPT_VALUEERROR") == "1" else (InputError,)


def run_reader(
    read: Callable[[], object],
    names: Sequence[str | os.PathLike],
    validate: Callable[[object], None] | None = None,
    valid_input: bool = False,
):
    """Run ``read()`` under the contract; returns its result, or None when it raised a proper InputError.

    ``names``: paths any of which the error message may name (the file, or the folder it lies in).
    ``valid_input``: the case is an unmutated valid file (under an odd name, perhaps): an error is a failure.
    Any other exception propagates (Hypothesis records it as a failure and shrinks the input).
    """
    peak = _CasePeak()
    try:
        with time_limit():
            result = read()
    except _ACCEPTED as exc:
        if valid_input:
            raise ContractViolation(f"a valid file was rejected: {exc}") from exc
        check_input_error(exc, names)
        check_memory(peak)
        return None
    check_memory(peak)
    if validate is not None:
        validate(result)
    event("read: a valid result")
    return result


def assert_finite(name: str, arr, allow_inf: bool = False) -> None:
    a = np.asarray(arr)
    if a.dtype.kind not in "fc":
        return
    bad = np.isnan(a) if allow_inf else ~np.isfinite(a)
    if bad.any():
        raise ContractViolation(f"{name}: {int(bad.sum())} {'NaN' if allow_inf else 'non-finite'} values in the output")


# --- byte mutations -------------------------------------------------------------------------------------

#: Byte strings that make parsers take their odd branches: sign bits, all-ones lengths, NaN/inf bit patterns.
INTERESTING_CHUNKS = (
    b"\x00", b"\xff", b"\x7f", b"\x80", b"\x00\x00\x00\x00", b"\xff\xff\xff\xff", b"\xff\xff\xff\x7f",
    b"\x00\x00\x00\x80", b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f", b"\x00\x00\x80\xff", b"\x7f\xc0\x00\x00",
    b"\x00\x00\x00\x00\x00\x00\xf8\x7f", b"\xff\xff\xff\xff\xff\xff\xff\xff", b"\x00\x96\x98\x00",
    b"\n", b"\r\n", b" ", b"-1", b"nan", b"inf", b"1e309", b"99999999999",
)  # fmt: skip


@st.composite
def mutated_bytes(draw, seed: bytes, hot: int = 0, max_ops: int = 4) -> bytes:
    """``seed`` after 0..max_ops random edits. ``hot``: length of the header region, which edits favour.

    Edits: truncate, flip one bit, set a byte, overwrite with an interesting chunk, insert, delete a span,
    duplicate a span. The shrinker moves toward fewer, smaller edits.
    """
    data = bytearray(seed)
    for _ in range(draw(st.integers(0, max_ops))):
        n = len(data)
        if n == 0:
            data += draw(st.binary(min_size=1, max_size=8))
            continue
        if hot and draw(st.booleans()):
            pos = draw(st.integers(0, min(hot, n) - 1))
        else:
            pos = draw(st.integers(0, n - 1))
        op = draw(st.sampled_from(("truncate", "flip", "byte", "chunk", "insert", "delete", "duplicate")))
        if op == "truncate":
            del data[pos:]
        elif op == "flip":
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte":
            data[pos] = draw(st.integers(0, 255))
        elif op == "chunk":
            chunk = draw(st.sampled_from(INTERESTING_CHUNKS))
            data[pos : pos + len(chunk)] = chunk
        elif op == "insert":
            data[pos:pos] = draw(st.one_of(st.sampled_from(INTERESTING_CHUNKS), st.binary(min_size=1, max_size=16)))
        elif op == "delete":
            del data[pos : pos + draw(st.integers(1, 64))]
        else:
            span = bytes(data[pos : pos + draw(st.integers(1, 64))])
            data[pos:pos] = span
    return bytes(data)


#: JSON values that readers trip on: wrong types, NaN / inf (Python's json reads them), huge ints, ragged arrays.
ODD_JSON_VALUES = (
    None, True, False, 0, -1, 1, 2**31, 10**30, -(10**30), 0.5, float("nan"), float("inf"), float("-inf"), 1e308,
    "", "x", "NaN", "../../etc/passwd", "rgb/\x00.png", [], {}, [0], [[1, 2], [3]], [[0.0] * 4] * 3, [[float("nan")] * 4] * 4,
    [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], {"a": 1}, list(range(50)),
)  # fmt: skip
#: Byte strings spliced into JSON text: nesting deeper than the interpreter's recursion limit, BOMs, bad UTF-8.
JSON_CHUNKS = (b"[" * 100_000, b'{"a":' * 60_000, b"\xef\xbb\xbf", b"\xff\xfe", b"\x00", b"NaN", b"-Infinity",
               b"1e999", b"\xe9", b'"\\ud800"', b"}", b"]", b",")  # fmt: skip


def _json_slots(doc, out: list, depth: int = 0) -> list:
    """Every (container, key) in a decoded JSON document, depth-first."""
    if depth > 12:
        return out
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for key, value in items:
        out.append((doc, key))
        _json_slots(value, out, depth + 1)
    return out


@st.composite
def mutated_json(draw, doc, max_ops: int = 3):
    """A deep copy of ``doc`` after 1..max_ops edits at random places: a value replaced by an odd one, a key
    deleted, a list element duplicated or dropped, a number scaled or negated."""
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, max_ops))):
        slots = _json_slots(doc, [])
        if not slots:
            break
        container, key = slots[draw(st.integers(0, len(slots) - 1))]
        op = draw(st.sampled_from(("replace", "replace", "delete", "duplicate", "scale")))
        if op == "replace":
            container[key] = copy.deepcopy(draw(st.sampled_from(ODD_JSON_VALUES)))
        elif op == "delete":
            del container[key]
        elif op == "duplicate" and isinstance(container, list):
            container.insert(key, copy.deepcopy(container[key]))
        elif op == "scale" and isinstance(container[key], (int, float)) and not isinstance(container[key], bool):
            container[key] = container[key] * draw(st.sampled_from((-1, 0, 2, 1e6, 1e-9, 1.5)))
    return doc


@st.composite
def json_text(draw, doc, max_ops: int = 3) -> bytes:
    """``doc`` as JSON bytes: unchanged, structurally mutated, and/or with bytes spliced in or cut."""
    import json

    if draw(st.booleans()):
        doc = draw(mutated_json(doc, max_ops))
    data = bytearray(json.dumps(doc, indent=1).encode())
    if draw(st.integers(0, 3)) == 0:
        pos = draw(st.integers(0, len(data)))
        data[pos:pos] = draw(st.sampled_from(JSON_CHUNKS))
    if draw(st.integers(0, 3)) == 0:
        data = bytearray(draw(mutated_bytes(bytes(data), max_ops=2)))
    return bytes(data)


def odd_name(stem: str, suffix: str, kind: str) -> str:
    """A file name: plain, with spaces and non-ASCII, or not valid UTF-8 (a surrogate-escaped str on Linux)."""
    if kind == "plain":
        return f"{stem}{suffix}"
    if kind == "unicode":
        return f"{stem} ü 日本{suffix}"
    return os.fsdecode(stem.encode() + b"\xff\xfe-latin1-\xe9" + suffix.encode())


NAME_KINDS = st.sampled_from(("plain", "plain", "unicode", "non-utf8"))


_SCRATCH: Path | None = None


def scratch_dir(name: str) -> Path:
    """A folder for one test module's cases, under one temporary root removed when the process exits."""
    global _SCRATCH
    if _SCRATCH is None:
        import atexit
        import shutil
        import tempfile

        _SCRATCH = Path(tempfile.mkdtemp(prefix="polysense-fuzz-"))
        atexit.register(shutil.rmtree, _SCRATCH, ignore_errors=True)
    folder = _SCRATCH / name
    folder.mkdir(exist_ok=True)
    return folder


def remove_scratch() -> None:
    """Remove the scratch root now (for a process that leaves through os._exit, which skips atexit)."""
    import shutil

    if _SCRATCH is not None:
        shutil.rmtree(_SCRATCH, ignore_errors=True)


def fresh_folder(work: Path, name: str) -> Path:
    """``work/name``, empty, with everything an earlier case left under ``work`` removed."""
    import shutil

    if work.exists():
        shutil.rmtree(work)
    folder = work / name
    folder.mkdir(parents=True)
    return folder


def write_case(folder: Path, name: str, data: bytes) -> Path:
    """Write one case's file, removing whatever the previous case left in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.iterdir():
        if old.is_dir():
            import shutil

            shutil.rmtree(old)
        else:
            old.unlink()
    path = folder / name
    path.write_bytes(data)
    return path
