"""SigMF recordings: read (with the `sigmf` package) into samples on exact GPS time, and write.

A capture's `core:datetime` is the UTC time of its sample `core:sample_start` (SPEC section 8). It
is read exactly, to the nanosecond (a double near 1.4e9 s resolves only 0.24 us): the GPS time of
a capture's first sample is an int of nanoseconds (gpstime), and times inside a capture are
offsets from it in seconds (floats, exact to far below a ns over any recording's length).
"""

from __future__ import annotations

import calendar
import hashlib
import re
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from foxhunt.flight import gpstime
from foxhunt.flight.flightlog import LogError
from foxhunt.outputs.files import optional_import

EXTRA = "signal"
# complex baseband datatypes read (sigmf scales the fixed-point ones to [-1, 1))
COMPLEX_TYPES = ("cf32_le", "ci16_le", "cf64_le", "ci32_le", "ci8", "cu8", "cf32_be", "ci16_be")
_DATETIME = re.compile(
    r"(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?(Z|[+-]00:00)?",
)


class RecordingError(LogError):
    """A bad recording or waveform file (one line naming the file and the problem)."""


@dataclass(frozen=True)
class Segment:
    """One capture: samples [start, start + count) of the recording, the first at GPS time gps_ns."""

    start: int
    count: int
    gps_ns: int


@dataclass
class Recording:
    """One UAV's recording: samples (S,) complex64, sample_rate [Hz], frequency [Hz] (centre), and
    its captures as segments on GPS time."""

    path: Path
    samples: np.ndarray
    sample_rate: float
    frequency: float
    datatype: str
    segments: list[Segment]

    def duration(self) -> float:
        return len(self.samples) / self.sample_rate

    def time_ns(self, index: float) -> int:
        """GPS time [ns] of the (fractional) sample index, in the capture that holds it."""
        seg = self.segment_of(int(np.floor(index)))
        return seg.gps_ns + round((index - seg.start) / self.sample_rate * 1e9)

    def segment_of(self, index: int) -> Segment:
        for seg in reversed(self.segments):
            if index >= seg.start:
                return seg
        return self.segments[0]


def parse_datetime(text: str) -> int:
    """GPS time [ns] of an ISO 8601 UTC time '2026-12-22T10:00:00.123456789Z' (exact, leap seconds
    from gpstime's table); ValueError for anything else."""
    m = _DATETIME.fullmatch(text.strip())
    if m is None:
        raise ValueError(f"not an ISO 8601 UTC time: {text[:40]!r}")
    y, mo, d, h, mi, s = (int(g) for g in m.groups()[:6])
    frac = m.group(7) or ""
    if not (1 <= mo <= 12 and 1 <= d <= 31 and h < 24 and mi < 60 and s < 60):
        raise ValueError(f"not a valid UTC time: {text[:40]!r}")
    unix_ns = calendar.timegm((y, mo, d, h, mi, s)) * gpstime.NS + int(frac.ljust(9, "0") or 0)
    return int(gpstime.unix_ns_to_gps_ns(np.array([unix_ns]))[0])


def _sigmf():
    return optional_import("sigmf", EXTRA, "foxhunt toa")


def read_recording(path: str | Path) -> Recording:
    """The recording of a .sigmf-meta file (its .sigmf-data beside it), checked: a complex
    datatype, one channel, a sample rate and a centre frequency, every capture with a
    core:datetime, a data file of whole samples matching its checksum, finite samples.
    Raises RecordingError naming the file."""
    path = Path(path)
    sigmf = _sigmf()
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # sigmf warns of a data file of partial samples: an error here
            rec = sigmf.fromfile(str(path), skip_checksum=True)  # checked below, after the size
    except Exception as exc:  # noqa: BLE001 - jsonschema, hash and file errors all become one line
        raise RecordingError(f"{path}: not a readable SigMF recording: {_why(exc)}") from None
    if not isinstance(rec, sigmf.SigMFFile):
        raise RecordingError(f"{path}: a SigMF collection, not one recording")
    datatype = rec.get_global_field("core:datatype")
    if datatype not in COMPLEX_TYPES:
        raise RecordingError(f"{path}: datatype {datatype!r} is not complex baseband ({', '.join(COMPLEX_TYPES)})")
    if rec.get_global_field("core:num_channels", 1) != 1:
        raise RecordingError(f"{path}: {rec.get_global_field('core:num_channels')} channels (one is read)")
    rate = rec.get_global_field("core:sample_rate")
    if not isinstance(rate, (int, float)) or not rate > 0:
        raise RecordingError(f"{path}: no core:sample_rate")
    captures = rec.get_captures()
    if not captures:
        raise RecordingError(f"{path}: no captures")
    freqs = {c.get("core:frequency") for c in captures}
    if len(freqs) != 1 or None in freqs:
        raise RecordingError(f"{path}: every capture needs the same core:frequency (found {sorted(map(str, freqs))})")
    data_file = rec.data_file
    if data_file is None:
        raise RecordingError(f"{path}: no data file")
    size = Path(data_file).stat().st_size
    sample_size = rec.get_sample_size()
    if size % sample_size:
        raise RecordingError(
            f"{path}: its data file {Path(data_file).name} is truncated ({size} bytes, not whole "
            f"{sample_size}-byte samples)"
        )
    count = size // sample_size
    want = rec.get_global_field("core:sha512")
    samples = None
    if datatype == "cf32_le" and count:
        # the samples as they lie in the file, read once and hashed chunk by chunk as they arrive
        # (while in cache): sigmf's reader would go through a structured (f4, f4) copy and a
        # conversion, and a separate pass for the checksum would read the file a second time
        offset = int(getattr(rec, "data_offset", 0) or 0)
        samples, digest = _read_cf32(Path(data_file), offset, (size - offset) // sample_size, want is not None)
    else:
        digest = _sha512(Path(data_file)) if want is not None else None
    if want is not None and digest != want:
        raise RecordingError(
            f"{path}: its data file {Path(data_file).name} does not match its core:sha512 (truncated or changed)"
        )
    segments = []
    for i, c in enumerate(captures):
        if "core:datetime" not in c:
            raise RecordingError(f"{path}: capture {i} has no core:datetime (the UTC time of its first sample)")
        try:
            ns = parse_datetime(str(c["core:datetime"]))
        except ValueError as exc:
            raise RecordingError(f"{path}: capture {i}: core:datetime {exc}") from None
        start = int(c.get("core:sample_start", 0))
        if start >= count:
            raise RecordingError(
                f"{path}: capture {i} starts at sample {start}, beyond the data file's {count} samples (truncated?)"
            )
        segments.append(Segment(start, 0, ns))
    ends = [s.start for s in segments[1:]] + [count]
    segments = [Segment(s.start, e - s.start, s.gps_ns) for s, e in zip(segments, ends)]
    last = max(
        (a.get("core:sample_start", 0) + a.get("core:sample_count", 0) for a in rec.get_annotations()), default=0
    )
    if last > count:
        raise RecordingError(f"{path}: annotations reach sample {last}, the data file holds {count} (truncated)")
    if samples is None:
        samples = np.ascontiguousarray(rec.read_samples(0, count) if count else np.zeros(0), dtype=np.complex64)
    if not np.isfinite(samples.view(np.float32)).all():  # the float view: no complex isfinite's two passes
        bad = ~np.isfinite(samples)
        first = int(np.flatnonzero(bad)[0])
        raise RecordingError(f"{path}: {int(bad.sum())} non-finite samples (the first at sample {first})")
    return Recording(path, samples, float(rate), float(freqs.pop()), str(datatype), segments)


def read_waveform(path: str | Path, sample_rate: float) -> np.ndarray:
    """The emitter's burst (L,) complex128 from a .npy file (complex samples at the recordings'
    rate) or a SigMF recording (its sample rate must be the recordings')."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            w = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise RecordingError(f"{path}: not a readable .npy file: {_why(exc)}") from None
        if w.ndim != 1 or not np.iscomplexobj(w):
            raise RecordingError(
                f"{path}: the waveform must be a 1-D array of complex samples (is {w.dtype} {w.shape})"
            )
    else:
        rec = read_recording(path)
        if rec.sample_rate != sample_rate:
            raise RecordingError(f"{path}: sample rate {rec.sample_rate:g} Hz, the recordings' is {sample_rate:g} Hz")
        w = rec.samples
    w = np.asarray(w, dtype=np.complex128)
    if len(w) < 2:
        raise RecordingError(f"{path}: the waveform has {len(w)} samples")
    if not np.isfinite(w).all():
        raise RecordingError(f"{path}: non-finite waveform samples")
    if not np.any(w):
        raise RecordingError(f"{path}: the waveform is all zeros")
    return w


def _read_cf32(path: Path, offset: int, count: int, digest: bool) -> tuple[np.ndarray, str | None]:
    """count cf32_le samples (count,) complex64 from byte offset of the data file, and the SHA-512 hex
    digest of the whole file (None unless digest): one read, each chunk hashed as it arrives."""
    samples = np.empty(count, dtype="<c8")
    raw = samples.view(np.uint8).data  # a writable memoryview of the bytes
    h = hashlib.sha512() if digest else None
    chunk = 1 << 20  # hashed while still in the L2 cache
    with open(path, "rb") as f:
        head = f.read(offset)
        if h is not None:
            h.update(head)
        got = 0
        while got < len(raw):
            n = f.readinto(raw[got : got + chunk])
            if not n:
                break
            if h is not None:
                h.update(raw[got : got + n])
            got += n
        if got < len(raw):  # the file changed under us: fewer samples than its size said
            raise RecordingError(f"{path}: the data file holds fewer samples than its size ({got} of {len(raw)} bytes)")
        if h is not None:
            for rest in iter(lambda: f.read(1 << 22), b""):
                h.update(rest)
    return samples.astype(np.complex64, copy=False), (h.hexdigest() if h is not None else None)


def _sha512(path: Path) -> str:
    h = hashlib.sha512()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:200]


def datetime_text(gps_ns: int) -> str:
    """The ISO 8601 UTC text (to the ns) of a GPS time [ns]: core:datetime's form."""
    approx = gps_ns // gpstime.NS + gpstime.GPS_EPOCH_UNIX
    leap = int(gpstime.gps_minus_utc(approx - int(gpstime.gps_minus_utc(approx))))
    unix_ns = gps_ns + (gpstime.GPS_EPOCH_UNIX - leap) * gpstime.NS
    s, ns = divmod(unix_ns, gpstime.NS)
    st = time.gmtime(s)
    return (
        f"{st.tm_year:04d}-{st.tm_mon:02d}-{st.tm_mday:02d}T{st.tm_hour:02d}:{st.tm_min:02d}:{st.tm_sec:02d}.{ns:09d}Z"
    )


def write_recording(
    path: str | Path,
    samples: np.ndarray,
    sample_rate: float,
    frequency: float,
    gps_ns: int | Sequence[int],
    datatype: str = "cf32_le",
    starts: Sequence[int] = (0,),
    author: str = "foxhunt",
) -> Path:
    """Write samples (S,) complex as a SigMF recording PATH.sigmf-meta + PATH.sigmf-data with the
    `sigmf` package (validated by it): one capture per start with core:datetime the UTC time of
    GPS time gps_ns [ns] (one per capture). datatype cf32_le or ci16_le (scaled by 2^15, clipped)."""
    sigmf = _sigmf()
    base = Path(path)
    if base.name.endswith(".sigmf-meta"):
        base = base.with_name(base.name[: -len(".sigmf-meta")])
    data = np.asarray(samples)
    if datatype == "cf32_le":
        raw = data.astype("<c8")
    elif datatype == "ci16_le":
        iq = np.stack([data.real, data.imag], axis=-1) * 2**15
        raw = np.clip(np.round(iq), -(2**15), 2**15 - 1).astype("<i2")
    else:
        raise ValueError(f"write_recording writes cf32_le or ci16_le, not {datatype!r}")
    data_path = base.with_name(base.name + ".sigmf-data")
    raw.tofile(data_path)
    meta = sigmf.SigMFFile(
        data_file=str(data_path),
        global_info={
            "core:datatype": datatype,
            "core:sample_rate": float(sample_rate),
            "core:version": sigmf.__specification__,
            "core:author": author,
        },
    )
    times = [gps_ns] if isinstance(gps_ns, int) else list(gps_ns)
    for start, ns in zip(starts, times, strict=True):
        meta.add_capture(int(start), metadata={"core:frequency": float(frequency), "core:datetime": datetime_text(ns)})
    meta_path = base.with_name(base.name + ".sigmf-meta")
    meta.tofile(str(meta_path), overwrite=True)
    return meta_path
