"""Exposure, camera and sensor metadata of one RAW photo, read through LibRaw and the EXIF.

``read_raw_metadata(path) -> RawMetadata`` reads what ``shadowfit capture init`` needs to know about
a photo: the exposure time (the exact EXIF rational and its float), ISO, f-number, focal length,
the focal-plane resolution (pixel pitch), camera make and model, when it was taken, and, of the raw
mosaic as LibRaw decodes it, the size, the CFA pattern and the black and white levels.
``read_raw_mosaic(path) -> (mosaic, RawMetadata)`` also returns the mosaic itself.

Two readers, and they must agree:

* rawpy (LibRaw) opens and unpacks the file: dimensions (``raw_image_visible``), CFA
  (``raw_pattern`` indexing ``color_desc``), levels (read after unpacking: LibRaw measures some
  cameras' black level from masked pixels while it unpacks), and its own shutter, ISO, aperture
  and focal length (``raw.other``, float32). A file LibRaw cannot open *and* unpack (a JPEG, a
  text file, a truncated DNG) is refused, so a truncated pixel block is caught here too.
* exifread parses the TIFF structure of TIFF-based RAW files (DNG, NEF, CR2, ARW, ORF, RW2, PEF,
  ...): Make, Model, ExposureTime as its exact rational, FNumber, FocalLength, ISOSpeedRatings
  (PhotographicSensitivity), DateTimeOriginal, FocalPlaneX/YResolution and their unit,
  ExposureProgram, BodySerialNumber, LensModel. A file that does not start like a TIFF (RAF, CRW,
  X3F, MRW) is not given to exifread; its values then come from LibRaw alone (see below).

Where both give a value (exposure, ISO, f-number, focal length) they must agree within
``FLOAT32_REL`` (LibRaw keeps float32) or :class:`RawFileError` is raised: the file is
inconsistent. ExposureTime written twice (TIFF/EP's IFD0 and the EXIF IFD) must agree too. The
date is not compared: LibRaw converts it to a POSIX time in the local zone (mktime), which a
camera clock's wall time in another zone's DST gap does not survive.

Where only one gives a value, it is used: without an EXIF ExposureTime, ``exposure_time`` is
LibRaw's float32 shutter as an exact binary fraction (no rounding to a "nice" ratio is invented);
an EXIF ISO of 65535 (Exif's "65535 or more") yields to LibRaw's larger value. ``make`` and
``model`` are "" and ``datetime_original`` None where no EXIF was read (rawpy does not expose
LibRaw's make and model).

Errors are :class:`RawFileError` (a ``ValueError``), one line that starts with the path as given:
"photos/IMG_0001.dng: no such file", "...: not a RAW image LibRaw can read (LibRawIOError:
Input/output error)", "...: no exposure time in the file (no EXIF ExposureTime, and LibRaw reports
none)", "...: exposure time must be > 0 s, got 0 s (EXIF ExposureTime 0)". LibRaw writes some
complaints ("Unexpected end of file") straight to the process's stderr (file descriptor 2); while
it reads, descriptor 2 is pointed at a temporary file, and what LibRaw wrote goes into the error
message instead of the terminal. A read that succeeds but made LibRaw report damaged data is
refused the same way. That redirect is process-wide for its duration (a few milliseconds to a
second): another thread's writes to stderr in that window are captured as well. No file is left
open.

References:
    Exif 2.32, CIPA DC-008-2019 (tags, types, FocalPlaneResolutionUnit 2 = inch, 3 = cm; 65535
        in PhotographicSensitivity means 65535 or more).
    TIFF/EP, ISO 12234-2:2001 (FocalPlaneResolutionUnit 4 = mm, 5 = um; IFD0 ExposureTime).
    LibRaw 0.22 API notes, https://www.libraw.org/docs (imgdata.other, color.black/cblack).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fractions
import os
import sys
import tempfile
import threading

FLOAT32_REL = 1e-6  # relative tolerance between LibRaw's float32 and the EXIF rational (float32 eps 6e-8)
ISO_SATURATED = 65535  # Exif: PhotographicSensitivity 65535 means "65535 or more"
MM_PER_M = 1000
# FocalPlaneResolutionUnit code -> length of the unit [m], exact: Exif 2 = inch (the default when
# the tag is absent), 3 = cm; TIFF/EP adds 4 = mm, 5 = um. 1 ("no absolute unit") gives none.
FOCAL_PLANE_UNIT_M = {
    2: fractions.Fraction(254, 10_000),
    3: fractions.Fraction(1, 100),
    4: fractions.Fraction(1, 1_000),
    5: fractions.Fraction(1, 1_000_000),
}
FOCAL_PLANE_UNIT_DEFAULT = 2
EXIF_DATETIME_FORMAT = "%Y:%m:%d %H:%M:%S"
EXIF_DATETIME_LENGTH = 19  # characters, "YYYY:MM:DD HH:MM:SS"
ISO_DATETIME_FORMAT = "%Y-%m-%dT%H:%M:%S"
TIFF_BYTE_ORDERS = (b"II", b"MM")  # the first two bytes of every TIFF-based RAW file
HEADER_BYTES = 16

_STDERR_LOCK = threading.Lock()


class RawFileError(ValueError):
    """A RAW file that cannot be read, or whose metadata is missing or inconsistent (one line)."""


@dataclasses.dataclass(frozen=True)
class RawMetadata:
    """What a RAW photo says about its exposure, camera and sensor.

    Attributes:
        path: the file, as given (``os.fspath``).
        make: camera maker (EXIF Make, stripped), e.g. "NIKON CORPORATION"; "" if unknown.
        model: camera model (EXIF Model, stripped), e.g. "NIKON D5100"; "" if unknown.
        exposure_time_s: exposure time t [s], > 0, = float(exposure_time).
        exposure_time: t [s] as stored, a ``fractions.Fraction`` (EXIF ExposureTime 1/250 ->
            Fraction(1, 250)).
        iso: ISO speed (EXIF ISOSpeedRatings / PhotographicSensitivity) [1], or None.
        f_number: aperture N = f / D [1] (EXIF FNumber), or None.
        focal_length_m: focal length f [m] (EXIF FocalLength / 1000), or None.
        focal_plane_resolution_px_per_m: sensor pixels per metre (x, y) [px/m], i.e. 1 / pixel
            pitch, from FocalPlaneX/YResolution and their unit; or None. Cameras compute it for
            their output image (Canon: the JPEG width over the sensor width), which may be a few
            pixels narrower than the raw mosaic.
        datetime_original: when the photo was taken, "YYYY-MM-DDTHH:MM:SS" (camera-local time,
            EXIF DateTimeOriginal), or None (absent, or blank as from a camera with an unset clock).
        width_px: width of the raw mosaic as LibRaw decodes it (``raw_image_visible``) [px].
        height_px: its height [px].
        cfa_pattern: the colour filter array's repeating cell, row-major, as letters of
            ``color_desc`` ("RGGB"; 36 letters for a 6x6 X-Trans cell); None for a sensor without
            a CFA (monochrome).
        black_level_dn: black level of each cell position [DN], in ``cfa_pattern`` order
            (RGGB -> (R, G1, G2, B)); one entry where there is no CFA.
        white_level_dn: white (saturation) level [DN].
        exposure_program: EXIF ExposureProgram (1 = manual, 2 = program, 3 = aperture priority,
            4 = shutter priority, ...), or None.
        lens_model: EXIF LensModel (or LibRaw's lens name), or None.
        body_serial_number: EXIF BodySerialNumber, or None.
    """

    path: str
    make: str
    model: str
    exposure_time_s: float
    exposure_time: fractions.Fraction
    iso: int | None
    f_number: float | None
    focal_length_m: float | None
    focal_plane_resolution_px_per_m: tuple | None
    datetime_original: str | None
    width_px: int
    height_px: int
    cfa_pattern: str | None
    black_level_dn: tuple
    white_level_dn: int
    exposure_program: int | None = None
    lens_model: str | None = None
    body_serial_number: str | None = None

    def sensor_size_m(self, width_px: int | None = None, height_px: int | None = None):
        """Size (width, height) [m] of ``width_px`` x ``height_px`` pixels on the sensor.

        Args:
            width_px: pixels across [px]; default the mosaic's ``width_px``.
            height_px: pixels down [px]; default the mosaic's ``height_px``.

        Returns:
            (width_px / x resolution, height_px / y resolution) [m], or None without a
            focal-plane resolution.
        """
        if self.focal_plane_resolution_px_per_m is None:
            return None
        x_res, y_res = self.focal_plane_resolution_px_per_m
        width = self.width_px if width_px is None else width_px
        height = self.height_px if height_px is None else height_px
        return width / x_res, height / y_res


def read_raw_metadata(path) -> RawMetadata:
    """Read a RAW photo's metadata (see the module docstring for sources and checks).

    Args:
        path: a RAW file (str or path-like): DNG, NEF, CR2, ARW, ... anything LibRaw decodes.

    Returns:
        A :class:`RawMetadata`.

    Raises:
        RawFileError: the file is missing, not a RAW image LibRaw can read (or truncated), has no
            exposure time, an exposure time <= 0, or values that LibRaw and the EXIF disagree on.
    """
    return _read(path, with_mosaic=False)[1]


def read_raw_mosaic(path):
    """The raw mosaic and the metadata of a RAW photo, from one read.

    Args:
        path: a RAW file, as for :func:`read_raw_metadata`.

    Returns:
        (mosaic, metadata): the mosaic [DN], uint16 (height_px, width_px), LibRaw's
        ``raw_image_visible`` (margins cut, not rotated, not black-subtracted), a copy owned by the
        caller; and the :class:`RawMetadata`.

    Raises:
        RawFileError: as :func:`read_raw_metadata`.
    """
    return _read(path, with_mosaic=True)


def _read(path, *, with_mosaic):
    """(mosaic or None, RawMetadata) for ``path``."""
    name = os.fspath(path)
    if isinstance(name, bytes):
        name = os.fsdecode(name)
    header = _header(name)
    libraw = _read_libraw(name, with_mosaic)
    exif = _read_exif(name) if header[:2] in TIFF_BYTE_ORDERS else {}
    return libraw.pop("mosaic"), _merge(name, libraw, exif)


def _header(name):
    """The first bytes of the file; RawFileError where it cannot be opened."""
    try:
        with open(name, "rb") as handle:
            return handle.read(HEADER_BYTES)
    except FileNotFoundError:
        raise RawFileError(f"{name}: no such file") from None
    except IsADirectoryError:
        raise RawFileError(f"{name}: is a directory, not a RAW file") from None
    except OSError as error:
        raise RawFileError(f"{name}: cannot read ({error.strerror or error})") from None


def _read_libraw(name, with_mosaic):
    """What LibRaw reports: mosaic (or None), shape, CFA, levels, shutter, ISO, aperture, focal length."""
    import rawpy  # LibRaw only where RAW files are read

    failure = None
    with _captured_stderr() as said:
        try:
            found = _libraw_values(rawpy, name, with_mosaic)
        except (rawpy.LibRawError, NotImplementedError) as error:
            failure = error
    complaint = _libraw_said(name, said)
    if failure is not None:
        detail = failure.args[0] if failure.args else failure
        detail = detail.decode("ascii", "replace") if isinstance(detail, bytes) else str(detail)
        raise RawFileError(f"{name}: not a RAW image LibRaw can read ({type(failure).__name__}: {detail}"
                           f"{'; LibRaw: ' + complaint if complaint else ''})")
    if complaint:
        raise RawFileError(f"{name}: LibRaw reported damaged data ({complaint})")
    return found


def _libraw_values(rawpy, name, with_mosaic):
    """Open and unpack ``name`` with rawpy; the values :func:`_read_libraw` returns."""
    with rawpy.imread(name) as raw:
        visible = raw.raw_image_visible  # unpacks: truncated pixel data fails here
        if visible.ndim != 2:
            raise RawFileError(f"{name}: not a CFA mosaic (LibRaw decodes {visible.shape[2]} samples per pixel: "
                               f"a linear DNG or a Foveon file)")
        pattern = raw.raw_pattern
        desc = raw.color_desc.decode("ascii", "replace")
        per_channel = [int(v) for v in raw.black_level_per_channel]  # after unpacking, see the module doc
        other, lens = raw.other, raw.lens
        return {
            "mosaic": visible.copy() if with_mosaic else None,
            "height_px": int(visible.shape[0]),
            "width_px": int(visible.shape[1]),
            "cfa_pattern": None if pattern is None else "".join(desc[i] for i in pattern.ravel()),
            "black_level_dn": (per_channel[0],) if pattern is None else tuple(per_channel[i] for i in pattern.ravel()),
            "white_level_dn": int(raw.white_level),
            "shutter_s": float(other.shutter_speed),
            "iso": float(other.iso_speed),
            "aperture": float(other.aperture),
            "focal_length_mm": float(other.focal_length),
            "lens_model": lens.model.strip() or None,
        }


def _libraw_said(name, said):
    """What LibRaw wrote to stderr, on one line ("; " between lines, its "<file>: " prefixes cut), or ""."""
    lines = [line.strip().removeprefix(f"{name}:").strip() for line in "".join(said).splitlines()]
    return "; ".join(line for line in lines if line)


@contextlib.contextmanager
def _captured_stderr():
    """Point file descriptor 2 at a temporary file meanwhile; yield a list that then holds its text.

    LibRaw's C code writes its complaints to fd 2 directly; Python-level stderr is flushed first so
    that its earlier output still reaches the terminal. Where fd 2 cannot be duplicated (closed),
    nothing is redirected.
    """
    said = []
    with _STDERR_LOCK:
        try:
            saved = os.dup(2)
        except OSError:
            yield said
            return
        try:
            with tempfile.TemporaryFile() as sink:
                _flush_stderr()
                os.dup2(sink.fileno(), 2)
                try:
                    yield said
                finally:
                    _flush_stderr()
                    os.dup2(saved, 2)
                    sink.seek(0)
                    said.append(sink.read().decode("utf-8", "replace"))
        finally:
            os.close(saved)


def _flush_stderr():
    """Flush Python's sys.stderr where there is one."""
    if sys.stderr is not None:
        with contextlib.suppress(OSError, ValueError):
            sys.stderr.flush()


def _read_exif(name):
    """exifread's tags of a TIFF-based file, {"EXIF ExposureTime": IfdTag, ...}; {} where it finds none."""
    import exifread  # only where RAW files are read

    with _captured_stderr():  # exifread logs damaged fields as warnings; keep them off the terminal
        try:
            with open(name, "rb") as handle:
                return dict(exifread.process_file(handle, details=False, extract_thumbnail=False))
        except Exception as error:  # exifread's parser fails in many ways on damaged TIFF structures
            raise RawFileError(f"{name}: LibRaw reads it, but its EXIF is damaged "
                               f"({type(error).__name__}: {error})") from None


def _merge(name, libraw, exif):
    """One RawMetadata from LibRaw's values and the EXIF tags, checking where both give one."""
    exposure = _exposure(name, libraw, exif)
    iso = _iso(name, libraw, exif)
    f_number = _agreed(name, "f-number", "", _positive(_exif_number(exif, "EXIF FNumber")), libraw["aperture"],
                       "EXIF FNumber")
    focal_mm = _agreed(name, "focal length", " mm", _positive(_exif_number(exif, "EXIF FocalLength")),
                       libraw["focal_length_mm"], "EXIF FocalLength")
    program = _exif_int(exif, "EXIF ExposureProgram")
    return RawMetadata(
        path=name,
        make=_exif_text(exif, "Image Make") or "",
        model=_exif_text(exif, "Image Model") or "",
        exposure_time_s=float(exposure),
        exposure_time=exposure,
        iso=iso,
        f_number=None if f_number is None else float(f_number),
        focal_length_m=None if focal_mm is None else float(fractions.Fraction(focal_mm) / MM_PER_M),
        focal_plane_resolution_px_per_m=_focal_plane_resolution(exif),
        datetime_original=_datetime(exif),
        width_px=libraw["width_px"],
        height_px=libraw["height_px"],
        cfa_pattern=libraw["cfa_pattern"],
        black_level_dn=libraw["black_level_dn"],
        white_level_dn=libraw["white_level_dn"],
        exposure_program=program,
        lens_model=_exif_text(exif, "EXIF LensModel") or libraw["lens_model"],
        body_serial_number=_exif_text(exif, "EXIF BodySerialNumber"),
    )


def _exposure(name, libraw, exif):
    """The exposure time [s] as a Fraction, > 0: the EXIF IFD's (else IFD0's, TIFF/EP), checked against
    LibRaw's and against the other IFD's; LibRaw's alone where the file stores none."""
    stored = [(label, _exif_fraction(name, exif, key, label))
              for key, label in (("EXIF ExposureTime", "EXIF ExposureTime"), ("Image ExposureTime", "IFD0 ExposureTime"))]
    stored = [(label, value) for label, value in stored if value is not None]
    shutter = libraw["shutter_s"]
    if stored:
        label, exposure = stored[0]
        source = f"{label} {exposure}"
    elif shutter != 0:
        exposure, source = fractions.Fraction(shutter), f"LibRaw shutter {shutter!r}"
    else:
        raise RawFileError(f"{name}: no exposure time in the file (no EXIF ExposureTime, and LibRaw reports none)")
    if not exposure > 0:
        raise RawFileError(f"{name}: exposure time must be > 0 s, got {float(exposure):g} s ({source})")
    if stored and shutter != 0 and not _close(shutter, exposure):
        raise RawFileError(f"{name}: LibRaw's exposure time {shutter!r} s disagrees with {source} s "
                           f"(= {float(exposure)!r} s)")
    for other_label, other in stored[1:]:
        if other != exposure:
            raise RawFileError(f"{name}: the file holds two exposure times, {source} s and {other_label} {other} s")
    return exposure


def _iso(name, libraw, exif):
    """ISO speed [1] or None: the EXIF's, checked against LibRaw's; LibRaw's where EXIF says 65535+."""
    stored = _exif_int(exif, "EXIF ISOSpeedRatings") or _exif_int(exif, "Image ISOSpeedRatings") or None
    reported = libraw["iso"] if libraw["iso"] > 0 else None
    if stored is not None and stored >= ISO_SATURATED:
        return round(reported) if reported is not None and reported > stored else stored
    value = _agreed(name, "ISO speed", "", stored, reported, "EXIF ISOSpeedRatings")
    return None if value is None else round(value)


def _agreed(name, what, unit, stored, reported, tag):
    """``stored`` (EXIF) where given, else LibRaw's ``reported`` (0 = none); RawFileError if they differ."""
    reported = reported if reported else None
    if stored is not None and reported is not None and not _close(reported, stored):
        raise RawFileError(f"{name}: LibRaw's {what} {reported:g}{unit} disagrees with {tag} "
                           f"{float(stored):g}{unit}")
    return stored if stored is not None else reported


def _close(reported, stored):
    """Whether LibRaw's float32 ``reported`` equals ``stored`` within FLOAT32_REL."""
    return abs(reported - float(stored)) <= FLOAT32_REL * abs(float(stored))


def _positive(value):
    """``value`` where > 0, else None (cameras write 0 for "unknown", e.g. a manual lens's FNumber)."""
    return value if value is not None and value > 0 else None


def _first(exif, key):
    """The first value of an EXIF tag, or None where it is absent or empty."""
    tag = exif.get(key)
    values = getattr(tag, "values", None)
    if isinstance(values, (list, tuple)) and values:
        return values[0]
    return None


def _exif_fraction(name, exif, key, label):
    """A numeric tag's first value as an exact Fraction (None where absent); RawFileError for x/0."""
    value = _first(exif, key)
    if value is None:
        return None
    if isinstance(value, fractions.Fraction):
        if value.denominator == 0:
            raise RawFileError(f"{name}: {label} {value.numerator}/0 is not a number")
        return fractions.Fraction(value.numerator, value.denominator)
    if isinstance(value, (int, float)):
        return fractions.Fraction(value)
    return None


def _exif_number(exif, key):
    """A numeric tag's first value as a Fraction, or None (absent, not a number, or x/0)."""
    value = _first(exif, key)
    if isinstance(value, fractions.Fraction):
        return None if value.denominator == 0 else fractions.Fraction(value.numerator, value.denominator)
    if isinstance(value, (int, float)):
        return fractions.Fraction(value)
    return None


def _exif_int(exif, key):
    """An integer tag's first value, or None."""
    value = _first(exif, key)
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _exif_text(exif, key):
    """An ASCII tag's text, stripped of spaces and NULs, or None where absent or empty."""
    tag = exif.get(key)
    values = getattr(tag, "values", None)
    if isinstance(values, bytes):
        values = values.decode("ascii", "replace")
    if not isinstance(values, str):
        return None
    return values.strip(" \0\t\r\n") or None


def _focal_plane_resolution(exif):
    """(x, y) [px/m] from FocalPlaneX/YResolution and FocalPlaneResolutionUnit, or None."""
    x_res = _positive(_exif_number(exif, "EXIF FocalPlaneXResolution"))
    y_res = _positive(_exif_number(exif, "EXIF FocalPlaneYResolution"))
    unit = _exif_int(exif, "EXIF FocalPlaneResolutionUnit")
    unit_m = FOCAL_PLANE_UNIT_M.get(FOCAL_PLANE_UNIT_DEFAULT if unit is None else unit)
    if x_res is None or y_res is None or unit_m is None:
        return None
    return float(x_res / unit_m), float(y_res / unit_m)


def _datetime(exif):
    """EXIF DateTimeOriginal as "YYYY-MM-DDTHH:MM:SS", or None (absent, blank or malformed)."""
    text = _exif_text(exif, "EXIF DateTimeOriginal")
    if text is None:
        return None
    try:
        moment = datetime.datetime.strptime(text[:EXIF_DATETIME_LENGTH], EXIF_DATETIME_FORMAT)
    except ValueError:
        return None
    return moment.strftime(ISO_DATETIME_FORMAT)

