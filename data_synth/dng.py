"""Minimal DNG encoder: one uncompressed 16-bit CFA (Bayer) frame per file.

The file is a little-endian TIFF (TIFF 6.0) laid out as

    header (8 B) | IFD0 + its values | EXIF IFD + its values | pixel data

IFD0 is the raw image itself (NewSubFileType 0, PhotometricInterpretation
32803 = CFA), stored as one strip of little-endian uint16 samples, row-major.
Every tag LibRaw reads for a DNG is written (the list, with types and values,
is in ``docs/dng.md``). Nothing nondeterministic (no clock) is read: the same
mosaic and metadata always give the same bytes; a date is written only when
``metadata.datetime_original`` gives one.

The EXIF IFD holds ExposureTime and ISOSpeedRatings, and optionally the tags
a real camera writes beside them (FNumber, ExposureProgram, DateTimeOriginal,
FocalLength, the focal-plane resolution, BodySerialNumber, LensModel, with
ExifVersion "0232" whenever any is set). A real Make/Model is allowed: LibRaw
then fills ``rgb_xyz_matrix`` from its table for that camera, and nothing
else it reports changes (docs/dng.md).

LibRaw refuses frames smaller than 22 x 22 px (``LibRawFileUnsupportedError``);
the encoder writes them, but a loader built on rawpy cannot read them back.

References:
    TIFF Revision 6.0, Adobe, 1992 (header, IFD, field types).
    Digital Negative (DNG) Specification 1.4.0.0, Adobe, 2012 (DNG tags).
    Exif 2.32, CIPA DC-008-2019 (EXIF IFD tags and types, LightSource and
        ExposureProgram codes, FocalPlaneResolutionUnit 2 = inch, 3 = cm).
    TIFF/EP, ISO 12234-2:2001 (DateTime in IFD0, CFAPattern).
"""

from __future__ import annotations

import dataclasses
import datetime
import fractions
import math
import os
import struct

import numpy as np

# TIFF field types (TIFF 6.0, section 2).
BYTE = 1
ASCII = 2
SHORT = 3
LONG = 4
RATIONAL = 5
UNDEFINED = 7
SRATIONAL = 10

_TYPE_FORMAT = {BYTE: "B", UNDEFINED: "B", SHORT: "H", LONG: "I", RATIONAL: "II", SRATIONAL: "ii"}
_TYPE_SIZE = {BYTE: 1, ASCII: 1, SHORT: 2, LONG: 4, RATIONAL: 8, UNDEFINED: 1, SRATIONAL: 8}

# Tag numbers (TIFF 6.0, TIFF/EP, Exif 2.32, DNG 1.4).
TAG_NEW_SUBFILE_TYPE = 254
TAG_IMAGE_WIDTH = 256
TAG_IMAGE_LENGTH = 257
TAG_BITS_PER_SAMPLE = 258
TAG_COMPRESSION = 259
TAG_PHOTOMETRIC_INTERPRETATION = 262
TAG_MAKE = 271
TAG_MODEL = 272
TAG_STRIP_OFFSETS = 273
TAG_ORIENTATION = 274
TAG_SAMPLES_PER_PIXEL = 277
TAG_ROWS_PER_STRIP = 278
TAG_STRIP_BYTE_COUNTS = 279
TAG_PLANAR_CONFIGURATION = 284
TAG_SOFTWARE = 305
TAG_DATE_TIME = 306
TAG_CFA_REPEAT_PATTERN_DIM = 33421
TAG_CFA_PATTERN = 33422
TAG_EXPOSURE_TIME = 33434
TAG_F_NUMBER = 33437
TAG_EXIF_IFD = 34665
TAG_EXPOSURE_PROGRAM = 34850
TAG_ISO_SPEED_RATINGS = 34855  # PhotographicSensitivity in Exif 2.3 and later
TAG_EXIF_VERSION = 36864
TAG_DATE_TIME_ORIGINAL = 36867
TAG_DATE_TIME_DIGITIZED = 36868
TAG_FOCAL_LENGTH = 37386
TAG_FOCAL_PLANE_X_RESOLUTION = 41486
TAG_FOCAL_PLANE_Y_RESOLUTION = 41487
TAG_FOCAL_PLANE_RESOLUTION_UNIT = 41488
TAG_BODY_SERIAL_NUMBER = 42033
TAG_LENS_MODEL = 42036
TAG_DNG_VERSION = 50706
TAG_DNG_BACKWARD_VERSION = 50707
TAG_UNIQUE_CAMERA_MODEL = 50708
TAG_CFA_PLANE_COLOR = 50710
TAG_CFA_LAYOUT = 50711
TAG_BLACK_LEVEL_REPEAT_DIM = 50713
TAG_BLACK_LEVEL = 50714
TAG_WHITE_LEVEL = 50717
TAG_DEFAULT_SCALE = 50718
TAG_DEFAULT_CROP_ORIGIN = 50719
TAG_DEFAULT_CROP_SIZE = 50720
TAG_COLOR_MATRIX1 = 50721
TAG_AS_SHOT_NEUTRAL = 50728
TAG_CALIBRATION_ILLUMINANT1 = 50778
TAG_ACTIVE_AREA = 50829

# Fixed values.
TIFF_MAGIC = 42
PHOTOMETRIC_CFA = 32803
COMPRESSION_NONE = 1
ORIENTATION_TOP_LEFT = 1
PLANAR_CHUNKY = 1
CFA_LAYOUT_RECTANGULAR = 1
DNG_VERSION = (1, 4, 0, 0)
DNG_BACKWARD_VERSION = (1, 1, 0, 0)
SOFTWARE = "shadowfit"
CONTAINER_BITS = 16  # bits per sample in the file; the sensor depth shows in white_level
MAX_DN = 65535  # DN, largest uint16 sample
MAX_SHORT = 65535
MAX_LONG = 2**32 - 1
MAX_SLONG = 2**31 - 1
WORD = 2  # B, TIFF 6.0 requires values to start on a word boundary

EXIF_VERSION = b"0232"  # Exif 2.32, UNDEFINED x4, written with any of the optional EXIF tags
EXIF_DATETIME_FORMAT = "%Y:%m:%d %H:%M:%S"  # 19 characters + NUL
ISO_DATETIME_FORMAT = "%Y-%m-%dT%H:%M:%S"  # DngMetadata.datetime_original
MM_PER_M = 1000
# FocalPlaneResolutionUnit (Exif 2.32: 2 = inch, 3 = centimetre; TIFF/EP's
# 4 = mm and 5 = um are not Exif values) and the length of each unit [m].
FOCAL_PLANE_UNIT_CODES = {"inch": 2, "cm": 3}
FOCAL_PLANE_UNIT_M = {"inch": 0.0254, "cm": 0.01}
# Exif ExposureProgram: 0 not defined, 1 manual, 2 normal program, 3 aperture
# priority, 4 shutter priority, 5 creative, 6 action, 7 portrait, 8 landscape.
EXPOSURE_PROGRAMS = range(0, 9)

# CFAPattern colour codes (TIFF/EP): 0 = red, 1 = green, 2 = blue.
CFA_COLOR_CODES = {"R": 0, "G": 1, "B": 2}
CFA_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")

# Exif 2.3 LightSource codes (0 unknown, 17 Standard light A, 21 D65, 255 other).
LIGHT_SOURCE_CODES = frozenset([0, 1, 2, 3, 4, *range(9, 25), 255])


@dataclasses.dataclass(frozen=True)
class DngMetadata:
    """What a DNG file says about the frame besides its pixels.

    Attributes:
        cfa_pattern: top-left 2x2 cell of the colour filter array, row-major:
            "RGGB", "BGGR", "GRBG" or "GBRG".
        black_level: black level [DN], one level for all four channels.
        white_level: white (saturation) level [DN], black_level < white_level
            <= 65535; 4095, 16383, 65535 for 12, 14, 16-bit sensors.
        exposure_time_s: exposure time t [s], > 0.
        iso: ISO speed rating [1], 1..65535.
        color_matrix1: XYZ -> camera matrix [1], 9 floats, row-major.
        as_shot_neutral: camera-space neutral (white) [1], 3 floats in (0, 1].
        make: camera maker, ASCII.
        model: camera model, ASCII.
        unique_camera_model: DNG UniqueCameraModel, ASCII.
        calibration_illuminant1: Exif LightSource code of color_matrix1
            (21 = D65, 17 = Standard light A).
        bits_per_sample: container bits per sample, always 16.
        f_number: aperture N = f / D [1], > 0 (FNumber), or None to leave
            the tag out.
        focal_length_m: lens focal length f [m], > 0 (FocalLength, written in
            mm), or None.
        datetime_original: when the frame was taken, "YYYY-MM-DDTHH:MM:SS"
            (camera-local time, no zone), or None. Written as IFD0 DateTime
            and EXIF DateTimeOriginal and DateTimeDigitized,
            "YYYY:MM:DD HH:MM:SS".
        exposure_program: Exif ExposureProgram code (1 = manual), 0..8, or None.
        focal_plane_resolution_px_per_m: pixels per metre on the sensor
            (x, y) [px/m], i.e. 1 / pixel pitch, or None. Written as
            FocalPlaneX/YResolution in ``focal_plane_resolution_unit``.
        focal_plane_resolution_unit: "cm" (Exif code 3, as Nikon writes) or
            "inch" (code 2, as Canon writes).
        body_serial_number: camera body serial number, ASCII, or None.
        lens_model: lens model name, ASCII, or None.

    The fields from ``f_number`` on default to None (tag not written;
    ``focal_plane_resolution_unit`` counts only with a resolution): a record
    that sets none of them gives the same bytes as before they existed.
    Setting any of them also writes ExifVersion "0232".
    ``exposure_time_s`` may be a ``fractions.Fraction``: it is written as
    that ratio where numerator and denominator fit 32 bits (a float gives the
    nearest such ratio, 1/250 -> 1/250).
    """

    cfa_pattern: str
    black_level: int
    white_level: int
    exposure_time_s: float
    iso: int
    color_matrix1: tuple
    as_shot_neutral: tuple
    make: str = "shadowfit"
    model: str = "synthetic"
    unique_camera_model: str = "shadowfit synthetic"
    calibration_illuminant1: int = 21
    bits_per_sample: int = CONTAINER_BITS
    f_number: float | None = None
    focal_length_m: float | None = None
    datetime_original: str | None = None
    exposure_program: int | None = None
    focal_plane_resolution_px_per_m: tuple | None = None
    focal_plane_resolution_unit: str = "cm"
    body_serial_number: str | None = None
    lens_model: str | None = None


@dataclasses.dataclass(frozen=True)
class _Entry:
    """One IFD entry: tag, field type, count and the packed value bytes."""

    tag: int
    field_type: int
    count: int
    payload: bytes


def encode_dng(mosaic: np.ndarray, metadata: DngMetadata) -> bytes:
    """Encode one CFA frame as the bytes of a DNG file.

    Args:
        mosaic: raw samples [DN], 2-D uint16 array (H, W), H and W even and
            >= 2, every value <= metadata.white_level.
        metadata: tags to write, see :class:`DngMetadata`.

    Returns:
        The complete file, little-endian; identical for identical inputs.

    Raises:
        ValueError: if the mosaic or a metadata field is out of range (the
            message names the field, the value and the unit).
    """
    _check_metadata(metadata)
    _check_mosaic(mosaic, metadata)
    height, width = mosaic.shape
    pixels = np.ascontiguousarray(mosaic, dtype="<u2").tobytes()

    exif_entries = _exif_entries(metadata)
    ifd0_offset = 8
    # StripOffsets and the EXIF pointer are LONGs, so the sizes do not
    # depend on their values: lay out with zeros, then fill them in.
    ifd0_size = len(_pack_ifd(_ifd0_entries(height, width, metadata, 0, 0, len(pixels)), ifd0_offset))
    exif_offset = _align(ifd0_offset + ifd0_size)
    exif_block = _pack_ifd(exif_entries, exif_offset)
    strip_offset = _align(exif_offset + len(exif_block))
    if strip_offset + len(pixels) > MAX_LONG:
        raise ValueError(
            f"mosaic of shape {mosaic.shape} needs {strip_offset + len(pixels)} B, "
            f"more than the {MAX_LONG} B a TIFF file can address"
        )
    ifd0_block = _pack_ifd(
        _ifd0_entries(height, width, metadata, strip_offset, exif_offset, len(pixels)), ifd0_offset
    )

    header = struct.pack("<2sHI", b"II", TIFF_MAGIC, ifd0_offset)
    out = bytearray(header)
    out += ifd0_block
    out += bytes(exif_offset - len(out))
    out += exif_block
    out += bytes(strip_offset - len(out))
    out += pixels
    return bytes(out)


def write_dng(path: str | os.PathLike, mosaic: np.ndarray, metadata: DngMetadata) -> None:
    """Write :func:`encode_dng`'s bytes to ``path`` (plain write, not atomic).

    Args:
        path: destination file; overwritten if it exists.
        mosaic: raw samples [DN], as for :func:`encode_dng`.
        metadata: tags to write, as for :func:`encode_dng`.

    Raises:
        ValueError: as :func:`encode_dng`; nothing is written then.
    """
    data = encode_dng(mosaic, metadata)
    with open(path, "wb") as handle:
        handle.write(data)


def _ifd0_entries(height, width, metadata, strip_offset, exif_offset, strip_bytes):
    """IFD0 entries (the raw image), sorted by tag."""
    colors = [CFA_COLOR_CODES[letter] for letter in metadata.cfa_pattern]
    entries = [
        _entry(TAG_NEW_SUBFILE_TYPE, LONG, [0]),
        _entry(TAG_IMAGE_WIDTH, LONG, [width]),
        _entry(TAG_IMAGE_LENGTH, LONG, [height]),
        _entry(TAG_BITS_PER_SAMPLE, SHORT, [metadata.bits_per_sample]),
        _entry(TAG_COMPRESSION, SHORT, [COMPRESSION_NONE]),
        _entry(TAG_PHOTOMETRIC_INTERPRETATION, SHORT, [PHOTOMETRIC_CFA]),
        _ascii(TAG_MAKE, metadata.make),
        _ascii(TAG_MODEL, metadata.model),
        _entry(TAG_STRIP_OFFSETS, LONG, [strip_offset]),
        _entry(TAG_ORIENTATION, SHORT, [ORIENTATION_TOP_LEFT]),
        _entry(TAG_SAMPLES_PER_PIXEL, SHORT, [1]),
        _entry(TAG_ROWS_PER_STRIP, LONG, [height]),
        _entry(TAG_STRIP_BYTE_COUNTS, LONG, [strip_bytes]),
        _entry(TAG_PLANAR_CONFIGURATION, SHORT, [PLANAR_CHUNKY]),
        _ascii(TAG_SOFTWARE, SOFTWARE),
        *_optional_ascii(TAG_DATE_TIME, _exif_datetime(metadata.datetime_original)),
        _entry(TAG_CFA_REPEAT_PATTERN_DIM, SHORT, [2, 2]),
        _entry(TAG_CFA_PATTERN, BYTE, colors),
        _entry(TAG_EXIF_IFD, LONG, [exif_offset]),
        _entry(TAG_DNG_VERSION, BYTE, list(DNG_VERSION)),
        _entry(TAG_DNG_BACKWARD_VERSION, BYTE, list(DNG_BACKWARD_VERSION)),
        _ascii(TAG_UNIQUE_CAMERA_MODEL, metadata.unique_camera_model),
        _entry(TAG_CFA_PLANE_COLOR, BYTE, [0, 1, 2]),
        _entry(TAG_CFA_LAYOUT, SHORT, [CFA_LAYOUT_RECTANGULAR]),
        _entry(TAG_BLACK_LEVEL_REPEAT_DIM, SHORT, [1, 1]),
        _entry(TAG_BLACK_LEVEL, SHORT, [metadata.black_level]),
        _entry(TAG_WHITE_LEVEL, SHORT, [metadata.white_level]),
        _entry(TAG_DEFAULT_SCALE, RATIONAL, [(1, 1), (1, 1)]),
        _entry(TAG_DEFAULT_CROP_ORIGIN, LONG, [0, 0]),
        _entry(TAG_DEFAULT_CROP_SIZE, LONG, [width, height]),
        _entry(
            TAG_COLOR_MATRIX1,
            SRATIONAL,
            [_rational(float(value), signed=True) for value in metadata.color_matrix1],
        ),
        _entry(
            TAG_AS_SHOT_NEUTRAL,
            RATIONAL,
            [_rational(float(value), signed=False) for value in metadata.as_shot_neutral],
        ),
        _entry(TAG_CALIBRATION_ILLUMINANT1, SHORT, [metadata.calibration_illuminant1]),
        _entry(TAG_ACTIVE_AREA, LONG, [0, 0, height, width]),
    ]
    return entries


def _exif_entries(metadata):
    """EXIF IFD entries: ExposureTime and ISOSpeedRatings, then the optional camera tags."""
    m = metadata
    entries = [
        _entry(TAG_EXPOSURE_TIME, RATIONAL, [_rational(m.exposure_time_s, signed=False)]),
        _entry(TAG_ISO_SPEED_RATINGS, SHORT, [m.iso]),
    ]
    optional = []
    if m.f_number is not None:
        optional.append(_entry(TAG_F_NUMBER, RATIONAL, [_rational(float(m.f_number), signed=False)]))
    if m.exposure_program is not None:
        optional.append(_entry(TAG_EXPOSURE_PROGRAM, SHORT, [m.exposure_program]))
    date = _exif_datetime(m.datetime_original)
    optional += _optional_ascii(TAG_DATE_TIME_ORIGINAL, date) + _optional_ascii(TAG_DATE_TIME_DIGITIZED, date)
    if m.focal_length_m is not None:
        focal_length_mm = float(m.focal_length_m) * MM_PER_M
        optional.append(_entry(TAG_FOCAL_LENGTH, RATIONAL, [_rational(focal_length_mm, signed=False)]))
    if m.focal_plane_resolution_px_per_m is not None:
        unit = m.focal_plane_resolution_unit
        per_unit = [float(v) * FOCAL_PLANE_UNIT_M[unit] for v in m.focal_plane_resolution_px_per_m]
        optional += [
            _entry(TAG_FOCAL_PLANE_X_RESOLUTION, RATIONAL, [_rational(per_unit[0], signed=False)]),
            _entry(TAG_FOCAL_PLANE_Y_RESOLUTION, RATIONAL, [_rational(per_unit[1], signed=False)]),
            _entry(TAG_FOCAL_PLANE_RESOLUTION_UNIT, SHORT, [FOCAL_PLANE_UNIT_CODES[unit]]),
        ]
    optional += _optional_ascii(TAG_BODY_SERIAL_NUMBER, m.body_serial_number)
    optional += _optional_ascii(TAG_LENS_MODEL, m.lens_model)
    if optional:
        optional.append(_entry(TAG_EXIF_VERSION, UNDEFINED, list(EXIF_VERSION)))
    return entries + optional


def _exif_datetime(text):
    """ "YYYY-MM-DDTHH:MM:SS" as Exif's "YYYY:MM:DD HH:MM:SS" (None stays None)."""
    if text is None:
        return None
    return datetime.datetime.strptime(text, ISO_DATETIME_FORMAT).strftime(EXIF_DATETIME_FORMAT)


def _optional_ascii(tag, text):
    """[the ASCII entry] for a string, [] for None."""
    return [] if text is None else [_ascii(tag, text)]


def _entry(tag, field_type, values):
    """An entry of numeric type; RATIONAL values are (numerator, denominator) pairs."""
    fmt = _TYPE_FORMAT[field_type]
    flat = [part for value in values for part in (value if len(fmt) == 2 else (value,))]
    payload = struct.pack("<" + fmt * len(values), *flat)
    return _Entry(tag, field_type, len(values), payload)


def _ascii(tag, text):
    """An ASCII entry: the text plus its terminating NUL (counted)."""
    payload = text.encode("ascii") + b"\0"
    return _Entry(tag, ASCII, len(payload), payload)


def _pack_ifd(entries, offset):
    """One IFD at file ``offset`` followed by its out-of-line values.

    Entries are written in ascending tag order; values longer than 4 bytes
    go after the IFD, each starting on a word boundary. The next-IFD offset
    is 0 (one image per file, and the EXIF IFD ends its own chain).
    """
    entries = sorted(entries, key=lambda e: e.tag)
    tags = [e.tag for e in entries]
    if len(set(tags)) != len(tags):
        raise ValueError(f"IFD holds a tag twice: {tags}")
    table_size = 2 + 12 * len(entries) + 4
    table = bytearray(struct.pack("<H", len(entries)))
    values = bytearray()
    for e in entries:
        if len(e.payload) <= 4:
            inline = e.payload + bytes(4 - len(e.payload))
        else:
            inline = struct.pack("<I", offset + table_size + len(values))
            values += e.payload + bytes(len(e.payload) % WORD)
        table += struct.pack("<HHI", e.tag, e.field_type, e.count) + inline
    table += struct.pack("<I", 0)
    return bytes(table + values)


def _align(offset):
    """The first word boundary at or after ``offset`` [B]."""
    return offset + offset % WORD


def _rational(value, *, signed):
    """(numerator, denominator) closest to ``value`` within the 32-bit range.

    1/125 gives (1, 125) exactly: the nearest fraction to a float that came
    from a simple ratio is that ratio. A ``fractions.Fraction`` whose terms
    fit is written as it is.
    """
    bound = MAX_SLONG if signed else MAX_LONG
    if isinstance(value, fractions.Fraction) and abs(value.numerator) <= bound and value.denominator <= bound:
        return value.numerator, value.denominator
    value = float(value)
    max_denominator = max(1, int((bound - 1) // max(abs(value), 1.0)))
    fraction = fractions.Fraction(value).limit_denominator(max_denominator)
    return fraction.numerator, fraction.denominator


def _check_mosaic(mosaic, metadata):
    """Raise ValueError unless mosaic is a 2-D uint16 array within the white level."""
    if not isinstance(mosaic, np.ndarray):
        raise ValueError(f"mosaic must be a numpy.ndarray, got {type(mosaic).__name__}")
    shape_ok = mosaic.ndim == 2 and all(n >= 2 and n % 2 == 0 for n in mosaic.shape)
    if mosaic.dtype != np.uint16 or not shape_ok:
        raise ValueError(
            "mosaic must be 2-D uint16 with even height and width >= 2 px, "
            f"got shape {mosaic.shape} {mosaic.dtype}"
        )
    peak = int(mosaic.max())
    if peak > metadata.white_level:
        raise ValueError(
            f"mosaic holds {peak} DN, above metadata.white_level {metadata.white_level} DN"
        )


def _check_metadata(metadata):
    """Raise ValueError naming the first out-of-range field of ``metadata``."""
    if not isinstance(metadata, DngMetadata):
        raise ValueError(f"metadata must be a DngMetadata, got {type(metadata).__name__}")
    m = metadata
    if m.cfa_pattern not in CFA_PATTERNS:
        raise ValueError(f"metadata.cfa_pattern must be one of {CFA_PATTERNS}, got {m.cfa_pattern!r}")
    if m.bits_per_sample != CONTAINER_BITS:
        raise ValueError(f"metadata.bits_per_sample must be {CONTAINER_BITS} bit, got {m.bits_per_sample!r}")
    _check_int("metadata.white_level", m.white_level, 1, MAX_DN, "DN")
    _check_int("metadata.black_level", m.black_level, 0, m.white_level - 1, "DN")
    _check_int("metadata.iso", m.iso, 1, MAX_SHORT, "(ISO speed)")
    _check_int("metadata.calibration_illuminant1", m.calibration_illuminant1, 0, MAX_SHORT, "(Exif LightSource)")
    if m.calibration_illuminant1 not in LIGHT_SOURCE_CODES:
        raise ValueError(
            "metadata.calibration_illuminant1 must be an Exif LightSource code "
            f"(0-4, 9-24, 255), got {m.calibration_illuminant1}"
        )
    t = _real("metadata.exposure_time_s", m.exposure_time_s, "s")
    if not t > 0:
        raise ValueError(f"metadata.exposure_time_s must be > 0 s, got {t}")
    if not 1 / (MAX_LONG - 1) <= t <= MAX_LONG:
        raise ValueError(
            f"metadata.exposure_time_s must be within [1/{MAX_LONG - 1}, {MAX_LONG}] s "
            f"to fit an Exif RATIONAL, got {t}"
        )
    matrix = _reals("metadata.color_matrix1", m.color_matrix1, 9)
    for value in matrix:
        if abs(value) >= MAX_SLONG:
            raise ValueError(f"metadata.color_matrix1 entries must be within +-{MAX_SLONG}, got {value}")
    for value in _reals("metadata.as_shot_neutral", m.as_shot_neutral, 3):
        if not 0 < value <= 1 or _rational(value, signed=False)[0] == 0:
            raise ValueError(f"metadata.as_shot_neutral entries must be in (0, 1], got {value}")
    for name in ("make", "model", "unique_camera_model"):
        _check_ascii(f"metadata.{name}", getattr(m, name))
    _check_camera_fields(m)


def _check_camera_fields(m):
    """Raise ValueError naming the first out-of-range optional camera field of ``m``."""
    for name, unit in (("f_number", "1"), ("focal_length_m", "m")):
        value = getattr(m, name)
        if value is None:
            continue
        number = _real(f"metadata.{name}", value, unit)
        scale = MM_PER_M if name == "focal_length_m" else 1
        if not number > 0 or number * scale >= MAX_LONG or _rational(number * scale, signed=False)[0] == 0:
            raise ValueError(f"metadata.{name} must be > 0 [{unit}] and fit an Exif RATIONAL, got {number}")
    if m.datetime_original is not None:
        text = m.datetime_original
        try:
            ok = isinstance(text, str) and _reformat(text) == text
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"metadata.datetime_original must be \"YYYY-MM-DDTHH:MM:SS\", got {text!r}")
    if m.exposure_program is not None:
        _check_int("metadata.exposure_program", m.exposure_program, EXPOSURE_PROGRAMS.start,
                   EXPOSURE_PROGRAMS.stop - 1, "(Exif ExposureProgram)")
    if m.focal_plane_resolution_unit not in FOCAL_PLANE_UNIT_CODES:
        raise ValueError(f"metadata.focal_plane_resolution_unit must be one of {tuple(FOCAL_PLANE_UNIT_CODES)}, "
                         f"got {m.focal_plane_resolution_unit!r}")
    if m.focal_plane_resolution_px_per_m is not None:
        for value in _reals("metadata.focal_plane_resolution_px_per_m", m.focal_plane_resolution_px_per_m, 2):
            per_unit = value * FOCAL_PLANE_UNIT_M[m.focal_plane_resolution_unit]
            if not value > 0 or per_unit >= MAX_LONG or _rational(per_unit, signed=False)[0] == 0:
                raise ValueError(f"metadata.focal_plane_resolution_px_per_m entries must be > 0 px/m and fit an "
                                 f"Exif RATIONAL, got {value}")
    for name in ("body_serial_number", "lens_model"):
        if getattr(m, name) is not None:
            _check_ascii(f"metadata.{name}", getattr(m, name))


def _reformat(text):
    """``text`` parsed as "YYYY-MM-DDTHH:MM:SS" and written back (ValueError if it does not parse)."""
    return datetime.datetime.strptime(text, ISO_DATETIME_FORMAT).strftime(ISO_DATETIME_FORMAT)


def _check_ascii(name, text):
    """Raise ValueError unless ``text`` is a non-empty ASCII string without NUL."""
    if not isinstance(text, str) or not text or not text.isascii() or "\0" in text:
        raise ValueError(f"{name} must be a non-empty ASCII string without NUL, got {text!r}")


def _check_int(name, value, low, high, unit):
    """Raise ValueError unless ``value`` is an int in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int {unit}, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}] {unit}, got {value}")


def _real(name, value, unit):
    """``value`` as a finite float, else ValueError."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number [{unit}], got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite [{unit}], got {number}")
    return number


def _reals(name, values, length):
    """``values`` as a list of ``length`` finite floats, else ValueError."""
    try:
        items = list(values)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of {length} numbers, got {values!r}") from None
    if len(items) != length:
        raise ValueError(f"{name} must hold {length} numbers, got {len(items)}")
    return [_real(name, item, "1") for item in items]
