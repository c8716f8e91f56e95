"""Round trips of data_synth.dng through the real decoder, rawpy (LibRaw).

What LibRaw 0.22 (rawpy 0.28) gives back for our files, checked here and
written down in docs/dng.md:

* raw_image / raw_image_visible: the mosaic, exactly (uint16, no margins).
* raw_pattern indexes color_desc b"RGBG" (second green = 3).
* other.shutter_speed (rawpy's name; there is no ``shutter``) = the
  ExposureTime rational, as float32; other.iso_speed = ISOSpeedRatings.
* camera_whitebalance = (1/n_R, 1/n_G, 1/n_B, 0) for AsShotNeutral n.
* rgb_xyz_matrix is LibRaw's built-in table entry for Make/Model (zeros for
  our make): ColorMatrix1 is NOT copied into it. ColorMatrix1 shows in
  color_matrix (rgb_cam) and daylight_whitebalance (pre_mul) instead, via
  dcraw's cam_xyz_coeff with the sRGB primaries.
* Truncated files raise rawpy.LibRawIOError (a LibRawFatalError).
* A real Make/Model (Nikon D5100, Canon EOS 5D Mark III, ...) changes only
  rgb_xyz_matrix (that camera's table entry): mosaic, levels, CFA, sizes,
  rgb_cam, white balances and the developed image stay those of our make.
* The optional camera tags (FNumber, FocalLength, DateTimeOriginal, ...)
  have their Exif types as exifread and tifffile read them, and LibRaw reads
  aperture, focal length, timestamp and lens model from them.
"""

from __future__ import annotations

import dataclasses
import datetime
import fractions
import hashlib
import io
import itertools
import struct

import exifread
from exifread.tags.fields import FieldType
from exifread.utils import Ratio
import numpy as np
import pytest
import rawpy
import tifffile

from data_synth.dng import DngMetadata, encode_dng, write_dng
from data_synth.tiff import read_linear_tiff, write_linear_tiff

PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
WHITE_LEVELS = (4095, 16383, 65535)  # DN, 12-, 14-, 16-bit sensors
CHANNEL = {"R": 0, "G": 1, "B": 2}
COLOR_MATRIX = (0.9, -0.3, -0.1, -0.4, 1.2, 0.2, -0.05, 0.15, 0.6)
AS_SHOT_NEUTRAL = (0.45, 1.0, 0.8)
# Linear sRGB (D65) -> XYZ, the xyz_rgb table LibRaw uses in cam_xyz_coeff.
XYZ_FROM_SRGB = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
FLOAT32_REL = 1e-6  # relative tolerance for values LibRaw keeps in float32
LIBRAW_MIN_SIZE = 22  # px, LibRaw rejects smaller frames
# SHA-256 of index_mosaic() with make_metadata() (and one variant), computed with the encoder as
# it was before the optional camera fields existed: their defaults must keep these bytes.
DEFAULT_SHA256 = "3a4147df041cd0138d65e9db0ee808f150b716975f85a1ade2157bb3144db982"
NIKON_SHA256 = "93b70467bfca68d346b61e186e00f77931e5e750938cbffe1720b06fc70dcc49"
# Cameras LibRaw has a table entry for, by make and model as the camera writes them.
REAL_CAMERAS = [
    ("NIKON CORPORATION", "NIKON D5100"),
    ("Nikon", "D5100"),
    ("Canon", "Canon EOS 5D Mark III"),
    ("SONY", "ILCE-7M3"),
    ("FUJIFILM", "X-T3"),
    ("OLYMPUS CORPORATION", "E-M1MarkII"),
    ("Phase One", "IQ180"),
]


def make_metadata(**changes) -> DngMetadata:
    """A valid metadata record with the given fields changed."""
    base = DngMetadata(
        cfa_pattern="RGGB",
        black_level=256,
        white_level=16383,
        exposure_time_s=1 / 125,
        iso=200,
        color_matrix1=COLOR_MATRIX,
        as_shot_neutral=AS_SHOT_NEUTRAL,
    )
    return dataclasses.replace(base, **changes)


def camera_metadata(**changes) -> DngMetadata:
    """make_metadata() with the EXIF tags a real camera (here a Nikon D5100) writes."""
    base = make_metadata(
        make="NIKON CORPORATION",
        model="NIKON D5100",
        unique_camera_model="Nikon D5100",
        exposure_time_s=fractions.Fraction(1, 250),
        iso=800,
        f_number=2.8,
        focal_length_m=0.035,
        datetime_original="2024-05-17T14:03:27",
        exposure_program=1,
        focal_plane_resolution_px_per_m=(204918.0, 204918.0),  # 4.88 um pitch
        body_serial_number="6012345",
        lens_model="AF-S DX Nikkor 35mm f/1.8G",
    )
    return dataclasses.replace(base, **changes)


def index_mosaic(shape=(64, 96)) -> np.ndarray:
    """A fixed 14-bit mosaic that does not depend on a random generator's version."""
    return (np.arange(shape[0] * shape[1], dtype=np.int64) * 7919 % 16384).astype(np.uint16).reshape(shape)


def random_mosaic(shape, white_level, seed=0) -> np.ndarray:
    """Uniform random DN in [0, white_level], both ends included."""
    return np.random.default_rng(seed).integers(0, white_level, shape, dtype=np.uint16, endpoint=True)


def odd_mosaics(white_level):
    """Mosaics with structure a decoder could get wrong (order, extremes, bytes)."""
    height, width = 48, 70
    rows, cols = np.indices((height, width))
    yield "zeros", np.zeros((height, width), np.uint16)
    yield "saturated", np.full((height, width), white_level, np.uint16)
    yield "checker", np.where((rows + cols) % 2 == 0, 0, white_level).astype(np.uint16)
    yield "index", ((rows * width + cols) % (white_level + 1)).astype(np.uint16)
    yield "byte_swapped", np.full((height, width), min(0x0102, white_level), np.uint16)
    yield "column_ramp", (cols * white_level // (width - 1)).astype(np.uint16)


def write_and_read(tmp_path, mosaic, metadata, name="frame.dng"):
    """Write a DNG, open it with rawpy and return what LibRaw reports."""
    path = tmp_path / name
    write_dng(path, mosaic, metadata)
    with rawpy.imread(str(path)) as raw:
        return {
            "raw_image": raw.raw_image.copy(),
            "raw_image_visible": raw.raw_image_visible.copy(),
            "raw_pattern": raw.raw_pattern.copy(),
            "color_desc": raw.color_desc,
            "num_colors": raw.num_colors,
            "black": list(raw.black_level_per_channel),
            "white": raw.white_level,
            "shutter_speed": raw.other.shutter_speed,
            "iso_speed": raw.other.iso_speed,
            "camera_whitebalance": list(raw.camera_whitebalance),
            "daylight_whitebalance": list(raw.daylight_whitebalance),
            "rgb_xyz_matrix": raw.rgb_xyz_matrix.copy(),
            "color_matrix": raw.color_matrix.copy(),
            "flip": raw.sizes.flip,
        }


def decoded_pattern(decoded) -> str:
    """The 2x2 CFA cell, row-major, as letters, from raw_pattern and color_desc."""
    desc = decoded["color_desc"].decode("ascii")
    return "".join(desc[index] for index in decoded["raw_pattern"].ravel())


def ifd_entries(data: bytes, offset: int):
    """(tag, type, count, value-or-offset field) of the IFD at ``offset``, as stored."""
    (count,) = struct.unpack_from("<H", data, offset)
    return [struct.unpack_from("<HHI4s", data, offset + 2 + 12 * i) for i in range(count)]


# --- pixels and CFA ---------------------------------------------------------


@pytest.mark.parametrize(
    ("pattern", "white_level"), list(itertools.product(PATTERNS, WHITE_LEVELS))
)
def test_random_mosaic_round_trips_exactly(tmp_path, pattern, white_level):
    mosaic = random_mosaic((64, 96), white_level, seed=white_level)
    metadata = make_metadata(cfa_pattern=pattern, white_level=white_level, black_level=white_level // 64)
    decoded = write_and_read(tmp_path, mosaic, metadata)
    for key in ("raw_image", "raw_image_visible"):
        assert decoded[key].dtype == np.uint16
        np.testing.assert_array_equal(decoded[key], mosaic)
    assert decoded["num_colors"] == 3
    assert decoded["color_desc"] == b"RGBG"
    assert decoded_pattern(decoded) == pattern
    assert decoded["flip"] == 0
    assert decoded["black"] == [metadata.black_level] * 4
    assert decoded["white"] == white_level


@pytest.mark.parametrize("white_level", WHITE_LEVELS)
def test_structured_mosaics_round_trip_exactly(tmp_path, white_level):
    for name, mosaic in odd_mosaics(white_level):
        decoded = write_and_read(tmp_path, mosaic, make_metadata(white_level=white_level), f"{name}.dng")
        np.testing.assert_array_equal(decoded["raw_image"], mosaic, err_msg=name)
        np.testing.assert_array_equal(decoded["raw_image_visible"], mosaic, err_msg=name)


@pytest.mark.parametrize("shape", [(64, 96), (96, 64), (22, 22), (24, 130), (130, 24)])
def test_non_square_sizes_keep_orientation(tmp_path, shape):
    mosaic = random_mosaic(shape, 16383, seed=shape[0] * shape[1])
    decoded = write_and_read(tmp_path, mosaic, make_metadata(cfa_pattern="GBRG"))
    assert decoded["raw_image"].shape == shape
    np.testing.assert_array_equal(decoded["raw_image"], mosaic)
    assert decoded_pattern(decoded) == "GBRG"


def test_black_level_zero_and_full_16_bit_range(tmp_path):
    mosaic = random_mosaic((32, 32), 65535, seed=7)
    mosaic[0, 0], mosaic[0, 1] = 0, 65535
    decoded = write_and_read(tmp_path, mosaic, make_metadata(black_level=0, white_level=65535))
    np.testing.assert_array_equal(decoded["raw_image"], mosaic)
    assert decoded["black"] == [0, 0, 0, 0]
    assert decoded["white"] == 65535


def test_libraw_rejects_frames_below_22_px(tmp_path):
    small = LIBRAW_MIN_SIZE - 2
    path = tmp_path / "small.dng"
    write_dng(path, np.zeros((small, small), np.uint16), make_metadata())
    with pytest.raises(rawpy.LibRawFileUnsupportedError):
        rawpy.imread(str(path))


# --- exposure and colour metadata --------------------------------------------


@pytest.mark.parametrize(
    ("exposure_time_s", "rational"),
    [(1 / 125, (1, 125)), (1 / 8000, (1, 8000)), (1 / 3, (1, 3)), (0.5, (1, 2)), (30.0, (30, 1)), (2.5e-3, (1, 400))],
)
def test_exposure_time_is_an_exact_rational_and_libraw_reads_it(tmp_path, exposure_time_s, rational):
    metadata = make_metadata(exposure_time_s=exposure_time_s, iso=1600)
    data = encode_dng(random_mosaic((32, 32), 16383), metadata)
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        exif = tif.pages[0].tags["ExifTag"].value
    assert exif["ExposureTime"] == rational
    assert exif["ISOSpeedRatings"] == 1600
    decoded = write_and_read(tmp_path, random_mosaic((32, 32), 16383), metadata)
    assert decoded["shutter_speed"] == pytest.approx(rational[0] / rational[1], rel=FLOAT32_REL)
    assert decoded["iso_speed"] == 1600


@pytest.mark.parametrize("neutral", [(0.45, 1.0, 0.8), (1.0, 0.6, 0.3), (0.5, 0.5, 0.5)])
def test_camera_whitebalance_is_reciprocal_of_as_shot_neutral(tmp_path, neutral):
    decoded = write_and_read(tmp_path, random_mosaic((32, 32), 16383), make_metadata(as_shot_neutral=neutral))
    multipliers = decoded["camera_whitebalance"]
    assert multipliers[:3] == pytest.approx([1 / n for n in neutral], rel=FLOAT32_REL)
    assert multipliers[3] == 0  # LibRaw leaves the second green multiplier unset
    assert multipliers[0] / multipliers[1] == pytest.approx(neutral[1] / neutral[0], rel=FLOAT32_REL)
    assert multipliers[2] / multipliers[1] == pytest.approx(neutral[1] / neutral[2], rel=FLOAT32_REL)


@pytest.mark.parametrize(
    ("matrix", "illuminant"),
    [(COLOR_MATRIX, 21), ((0.7, -0.2, -0.05, -0.3, 1.1, 0.25, -0.02, 0.2, 0.5), 17), ((1, 0, 0, 0, 1, 0, 0, 0, 1), 21)],
)
def test_color_matrix1_reaches_rgb_cam_not_rgb_xyz_matrix(tmp_path, matrix, illuminant):
    metadata = make_metadata(color_matrix1=matrix, calibration_illuminant1=illuminant)
    decoded = write_and_read(tmp_path, random_mosaic((32, 32), 16383), metadata)
    # rgb_xyz_matrix is LibRaw's built-in table entry for Make/Model; there
    # is none for "shadowfit", and the DNG ColorMatrix1 is not copied there.
    np.testing.assert_array_equal(decoded["rgb_xyz_matrix"], np.zeros((4, 3)))
    # dcraw's cam_xyz_coeff: cam_rgb = CM @ xyz_from_srgb, rows scaled to sum
    # to 1 (pre_mul = 1 / row sums), rgb_cam = pinv(cam_rgb).
    cam_rgb = np.reshape(matrix, (3, 3)) @ XYZ_FROM_SRGB
    row_sums = cam_rgb.sum(axis=1)
    rgb_cam = np.linalg.pinv(cam_rgb / row_sums[:, None])
    np.testing.assert_allclose(decoded["color_matrix"][:, :3], rgb_cam, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(decoded["color_matrix"][:, 3], 0)
    np.testing.assert_allclose(decoded["daylight_whitebalance"][:3], 1 / row_sums, rtol=FLOAT32_REL)


# --- the EXIF tags of a real camera --------------------------------------------


def test_camera_tags_have_their_exif_ids_types_and_counts():
    metadata = camera_metadata()
    data = encode_dng(index_mosaic(), metadata)
    ifd0 = ifd_entries(data, 8)
    assert (306, 2, 20) in [(tag, field_type, count) for tag, field_type, count, _ in ifd0]  # DateTime ASCII
    (exif_offset,) = struct.unpack("<I", dict((e[0], e[3]) for e in ifd0)[34665])
    exif = ifd_entries(data, exif_offset)
    serial, lens = len(metadata.body_serial_number) + 1, len(metadata.lens_model) + 1
    assert [(tag, field_type, count) for tag, field_type, count, _ in exif] == [
        (33434, 5, 1),  # ExposureTime RATIONAL
        (33437, 5, 1),  # FNumber RATIONAL
        (34850, 3, 1),  # ExposureProgram SHORT
        (34855, 3, 1),  # ISOSpeedRatings (PhotographicSensitivity) SHORT
        (36864, 7, 4),  # ExifVersion UNDEFINED x4
        (36867, 2, 20),  # DateTimeOriginal ASCII "YYYY:MM:DD HH:MM:SS\0"
        (36868, 2, 20),  # DateTimeDigitized
        (37386, 5, 1),  # FocalLength RATIONAL [mm]
        (41486, 5, 1),  # FocalPlaneXResolution RATIONAL
        (41487, 5, 1),  # FocalPlaneYResolution RATIONAL
        (41488, 3, 1),  # FocalPlaneResolutionUnit SHORT
        (42033, 2, serial),  # BodySerialNumber ASCII
        (42036, 2, lens),  # LensModel ASCII
    ]
    sizes = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 10: 8}
    for _, field_type, count, field in ifd0 + exif:
        if sizes[field_type] * count > 4:
            assert struct.unpack("<I", field)[0] % 2 == 0
    assert dict((e[0], e[3]) for e in exif)[36864] == b"0232"


@pytest.mark.parametrize(
    ("f_number", "ratio"), [(4.0, (4, 1)), (2.8, (14, 5)), (1.4, (7, 5)), (5.6, (28, 5)), (22.0, (22, 1))]
)
def test_camera_tags_read_back_through_exifread(f_number, ratio):
    data = encode_dng(index_mosaic(), camera_metadata(f_number=f_number))
    tags = exifread.process_file(io.BytesIO(data), details=False, extract_thumbnail=False)
    fnumber = tags["EXIF FNumber"]
    assert fnumber.field_type == FieldType.RATIO
    assert isinstance(fnumber.values[0], Ratio)
    assert (fnumber.values[0].num, fnumber.values[0].den) == ratio  # 2.8 = 28/10 = 14/5
    expected = {
        "EXIF ExposureTime": (FieldType.RATIO, [fractions.Fraction(1, 250)]),
        "EXIF ISOSpeedRatings": (FieldType.SHORT, [800]),
        "EXIF ExposureProgram": (FieldType.SHORT, [1]),
        "EXIF FocalLength": (FieldType.RATIO, [35]),
        "EXIF FocalPlaneXResolution": (FieldType.RATIO, [fractions.Fraction(204918, 100)]),
        "EXIF FocalPlaneYResolution": (FieldType.RATIO, [fractions.Fraction(204918, 100)]),
        "EXIF FocalPlaneResolutionUnit": (FieldType.SHORT, [3]),  # cm
        "EXIF ExifVersion": (FieldType.UNDEFINED, [ord(c) for c in "0232"]),
        "EXIF DateTimeOriginal": (FieldType.ASCII, "2024:05:17 14:03:27"),
        "EXIF DateTimeDigitized": (FieldType.ASCII, "2024:05:17 14:03:27"),
        "Image DateTime": (FieldType.ASCII, "2024:05:17 14:03:27"),
        "Image Make": (FieldType.ASCII, "NIKON CORPORATION"),
        "Image Model": (FieldType.ASCII, "NIKON D5100"),
        "EXIF BodySerialNumber": (FieldType.ASCII, "6012345"),
        "EXIF LensModel": (FieldType.ASCII, "AF-S DX Nikkor 35mm f/1.8G"),
    }
    for key, (field_type, values) in expected.items():
        assert (tags[key].field_type, tags[key].values) == (field_type, values), key
    assert str(tags["EXIF ExifVersion"]) == "0232"
    assert str(tags["EXIF ExposureTime"]) == "1/250"


def test_camera_tags_read_back_through_tifffile():
    data = encode_dng(index_mosaic(), camera_metadata(focal_plane_resolution_unit="inch"))
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        page = tif.pages[0]
        exif = page.tags["ExifTag"].value
        assert page.tags["DateTime"].value == "2024:05:17 14:03:27"
    assert exif["ExposureTime"] == (1, 250)
    assert exif["FNumber"] == (14, 5)
    assert exif["FocalLength"] == (35, 1)
    assert exif["DateTimeOriginal"] == "2024:05:17 14:03:27"
    assert exif["FocalPlaneResolutionUnit"] == 2  # inch
    numerator, denominator = exif["FocalPlaneXResolution"]
    assert numerator / denominator == pytest.approx(204918.0 * 0.0254, rel=1e-12)  # px/inch


@pytest.mark.parametrize(
    ("exposure", "rational"),
    [(fractions.Fraction(1, 8000), (1, 8000)), (fractions.Fraction(1, 3), (1, 3)), (fractions.Fraction(30), (30, 1)),
     (fractions.Fraction(10, 30), (1, 3)), (fractions.Fraction(13, 10), (13, 10)), (1 / 250, (1, 250))],
)
def test_fraction_exposure_is_written_as_that_ratio(exposure, rational):
    data = encode_dng(index_mosaic(), camera_metadata(exposure_time_s=exposure))
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        assert tif.pages[0].tags["ExifTag"].value["ExposureTime"] == rational


def test_libraw_reads_the_camera_tags(tmp_path):
    metadata = camera_metadata()
    path = tmp_path / "camera.dng"
    write_dng(path, index_mosaic(), metadata)
    with rawpy.imread(str(path)) as raw:
        other, lens = raw.other, raw.lens
    assert other.shutter_speed == pytest.approx(1 / 250, rel=FLOAT32_REL)
    assert other.iso_speed == 800
    assert other.aperture == pytest.approx(2.8, rel=FLOAT32_REL)
    assert other.focal_length == pytest.approx(35.0, rel=FLOAT32_REL)
    # LibRaw turns the local time into a POSIX time (mktime), rawpy back (fromtimestamp):
    # the wall-clock time survives outside a DST gap.
    assert other.timestamp == datetime.datetime(2024, 5, 17, 14, 3, 27)
    assert lens.model == "AF-S DX Nikkor 35mm f/1.8G"


@pytest.mark.parametrize(("make", "model"), REAL_CAMERAS)
def test_real_make_and_model_change_only_rgb_xyz_matrix(tmp_path, make, model):
    mosaic = random_mosaic((32, 48), 4095, seed=5)
    ours = make_metadata(cfa_pattern="GRBG", black_level=0, white_level=4095)
    theirs = dataclasses.replace(ours, make=make, model=model, unique_camera_model=f"{make} {model}")
    decoded = [write_and_read(tmp_path, mosaic, m, f"{i}.dng") for i, m in enumerate((ours, theirs))]
    for key in ("raw_image", "raw_image_visible", "raw_pattern", "color_matrix"):
        np.testing.assert_array_equal(decoded[1][key], decoded[0][key], err_msg=key)
    for key in ("color_desc", "num_colors", "black", "white", "camera_whitebalance", "daylight_whitebalance",
                "flip", "shutter_speed", "iso_speed"):
        assert decoded[1][key] == decoded[0][key], key
    np.testing.assert_array_equal(decoded[1]["raw_image"], mosaic)
    assert decoded_pattern(decoded[1]) == "GRBG"
    assert decoded[1]["black"] == [0] * 4 and decoded[1]["white"] == 4095  # no table black/white
    # The one change: rgb_xyz_matrix is that camera's table entry (zeros for our make).
    np.testing.assert_array_equal(decoded[0]["rgb_xyz_matrix"], np.zeros((4, 3)))
    assert np.abs(decoded[1]["rgb_xyz_matrix"][:3]).max() > 0.1
    with rawpy.imread(str(tmp_path / "0.dng")) as raw0, rawpy.imread(str(tmp_path / "1.dng")) as raw1:
        sizes = raw0.sizes, raw1.sizes
        options = dict(adjust_maximum_thr=0, use_camera_wb=True, no_auto_bright=True, gamma=(1, 1), output_bps=16)
        developed = raw0.postprocess(**options), raw1.postprocess(**options)
    assert sizes[1] == sizes[0]
    np.testing.assert_array_equal(developed[1], developed[0])


# --- full development ------------------------------------------------------


@pytest.mark.parametrize("pattern", PATTERNS)
def test_postprocess_develops_a_neutral_as_grey(tmp_path, pattern):
    metadata = make_metadata(cfa_pattern=pattern)
    signal = 4000  # DN above black in the green channel
    cell = [metadata.black_level + signal * AS_SHOT_NEUTRAL[CHANNEL[c]] for c in pattern]
    mosaic = np.tile(np.reshape(np.round(cell), (2, 2)), (32, 48)).astype(np.uint16)
    path = tmp_path / "neutral.dng"
    write_dng(path, mosaic, metadata)
    with rawpy.imread(str(path)) as raw:
        rgb = raw.postprocess(
            adjust_maximum_thr=0,
            use_camera_wb=True,
            no_auto_bright=True,
            gamma=(1, 1),
            output_bps=16,
            output_color=rawpy.ColorSpace.sRGB,
        )
    assert rgb.shape == (64, 96, 3)
    assert rgb.dtype == np.uint16
    # LibRaw scales green by 65535 / (white - black) and the others by the
    # camera white balance on top; sRGB rows of rgb_cam sum to 1.
    expected = signal * 65535 / (metadata.white_level - metadata.black_level)
    np.testing.assert_allclose(rgb.reshape(-1, 3), expected, rtol=1e-3)


# --- file structure and determinism -------------------------------------------


def test_tags_are_sorted_word_aligned_and_typed():
    data = encode_dng(random_mosaic((64, 96), 16383), make_metadata())
    assert data[:8] == b"II*\x00\x08\x00\x00\x00"
    ifd0 = ifd_entries(data, 8)
    tags = [entry[0] for entry in ifd0]
    assert tags == sorted(tags)
    types = {tag: (field_type, count) for tag, field_type, count, _ in ifd0}
    assert types[33422] == (1, 4)  # CFAPattern BYTE x4
    assert types[50721] == (10, 9)  # ColorMatrix1 SRATIONAL x9
    assert types[50728] == (5, 3)  # AsShotNeutral RATIONAL x3
    assert types[50706] == (1, 4)  # DNGVersion
    (exif_offset,) = struct.unpack("<I", dict((e[0], e[3]) for e in ifd0)[34665])
    exif = ifd_entries(data, exif_offset)
    assert [(tag, field_type, count) for tag, field_type, count, _ in exif] == [(33434, 5, 1), (34855, 3, 1)]
    sizes = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 10: 8}
    for _, field_type, count, field in ifd0 + exif:
        if sizes[field_type] * count > 4:
            assert struct.unpack("<I", field)[0] % 2 == 0
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        page = tif.pages[0]
        assert page.tags["DNGVersion"].value == b"\x01\x04\x00\x00"
        assert page.tags["StripOffsets"].value[0] % 2 == 0
        assert page.tags["StripByteCounts"].value == (64 * 96 * 2,)
        assert page.tags["ActiveArea"].value == (0, 0, 64, 96)
        assert page.tags["DefaultCropSize"].value == (96, 64)


def test_encode_dng_is_deterministic(tmp_path):
    mosaic = random_mosaic((64, 96), 16383)
    first = encode_dng(mosaic, make_metadata())
    second = encode_dng(mosaic.copy(), make_metadata())
    assert first == second
    write_dng(tmp_path / "a.dng", mosaic, make_metadata())
    assert (tmp_path / "a.dng").read_bytes() == first


def test_default_fields_keep_the_bytes_of_before():
    assert hashlib.sha256(encode_dng(index_mosaic(), make_metadata())).hexdigest() == DEFAULT_SHA256
    nikon = make_metadata(cfa_pattern="GBRG", make="NIKON CORPORATION", model="NIKON D5100",
                          unique_camera_model="Nikon D5100", exposure_time_s=1 / 8000, iso=6400)
    assert hashlib.sha256(encode_dng(index_mosaic(), nikon)).hexdigest() == NIKON_SHA256
    # Unset optional fields are the defaults; a Fraction exposure is the float's ratio.
    explicit = make_metadata(f_number=None, focal_length_m=None, datetime_original=None, exposure_program=None,
                             focal_plane_resolution_px_per_m=None, focal_plane_resolution_unit="cm",
                             body_serial_number=None, lens_model=None, exposure_time_s=fractions.Fraction(1, 125))
    assert hashlib.sha256(encode_dng(index_mosaic(), explicit)).hexdigest() == DEFAULT_SHA256


def test_camera_tags_are_deterministic():
    first = encode_dng(index_mosaic(), camera_metadata())
    assert encode_dng(index_mosaic(), camera_metadata()) == first
    assert encode_dng(index_mosaic(), camera_metadata(lens_model="AF-S DX Nikkor 35mm f/1.8G ")) != first


def test_non_contiguous_mosaic_encodes_like_its_copy():
    mosaic = random_mosaic((64, 192), 16383)[:, ::2]
    assert encode_dng(mosaic, make_metadata()) == encode_dng(np.ascontiguousarray(mosaic), make_metadata())


@pytest.mark.parametrize("shape", [(64, 96), (64, 96, 3)])
def test_linear_tiff_round_trips_and_is_deterministic(tmp_path, shape):
    image = random_mosaic(shape, 65535, seed=3)
    write_linear_tiff(tmp_path / "a.tif", image)
    write_linear_tiff(str(tmp_path / "b.tif"), image)
    assert (tmp_path / "a.tif").read_bytes() == (tmp_path / "b.tif").read_bytes()
    back = read_linear_tiff(tmp_path / "a.tif")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, image)


@pytest.mark.parametrize(
    "image",
    [np.zeros((8, 8), np.float32), np.zeros((8, 8, 4), np.uint16), np.zeros(8, np.uint16), [[0, 1]]],
    ids=["float32", "four_channels", "one_d", "list"],
)
def test_linear_tiff_rejects_bad_images(tmp_path, image):
    with pytest.raises(ValueError, match="image must be"):
        write_linear_tiff(tmp_path / "bad.tif", image)


# --- bad input -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("mosaic", "match"),
    [
        (np.zeros((64, 96), np.float32), r"mosaic must be 2-D uint16 .* got shape \(64, 96\) float32"),
        (np.zeros((64, 96), np.int32), r"mosaic must be 2-D uint16 .* int32"),
        (np.zeros((3, 5), np.uint16), r"mosaic must be 2-D uint16 .* got shape \(3, 5\) uint16"),
        (np.zeros((64, 95), np.uint16), r"mosaic must be 2-D uint16"),
        (np.zeros(64, np.uint16), r"mosaic must be 2-D uint16"),
        (np.zeros((4, 4, 3), np.uint16), r"mosaic must be 2-D uint16"),
        (np.full((4, 4), 16384, np.uint16), r"mosaic holds 16384 DN, above metadata.white_level 16383 DN"),
        ([[0, 1], [2, 3]], r"mosaic must be a numpy.ndarray"),
    ],
    ids=["float32", "int32", "odd", "odd_width", "one_d", "three_d", "above_white", "list"],
)
def test_bad_mosaic_raises(mosaic, match):
    with pytest.raises(ValueError, match=match):
        encode_dng(mosaic, make_metadata())


BAD_METADATA = [
    ("exposure_time_s", -0.01, r"metadata.exposure_time_s must be > 0 s, got -0.01"),
    ("exposure_time_s", 1e-12, r"metadata.exposure_time_s must be within .* s to fit an Exif RATIONAL, got 1e-12"),
    ("exposure_time_s", 5e9, r"metadata.exposure_time_s must be within"),
    ("exposure_time_s", 0.0, r"metadata.exposure_time_s must be > 0 s"),
    ("exposure_time_s", float("nan"), r"metadata.exposure_time_s must be finite"),
    ("cfa_pattern", "RGBG", r"metadata.cfa_pattern must be one of .* got 'RGBG'"),
    ("white_level", 70000, r"metadata.white_level must be in \[1, 65535\] DN, got 70000"),
    ("black_level", 16383, r"metadata.black_level must be in \[0, 16382\] DN, got 16383"),
    ("black_level", -1, r"metadata.black_level must be in"),
    ("black_level", 1.5, r"metadata.black_level must be an int DN"),
    ("iso", 0, r"metadata.iso must be in \[1, 65535\]"),
    ("color_matrix1", (1.0, 0.0), r"metadata.color_matrix1 must hold 9 numbers, got 2"),
    ("color_matrix1", (float("inf"),) * 9, r"metadata.color_matrix1 must be finite"),
    ("as_shot_neutral", (0.0, 1.0, 1.0), r"metadata.as_shot_neutral entries must be in \(0, 1\], got 0.0"),
    ("as_shot_neutral", (1.5, 1.0, 1.0), r"metadata.as_shot_neutral entries must be in \(0, 1\], got 1.5"),
    ("bits_per_sample", 14, r"metadata.bits_per_sample must be 16 bit, got 14"),
    ("calibration_illuminant1", 99, r"metadata.calibration_illuminant1 must be an Exif LightSource code"),
    ("make", "caméra", r"metadata.make must be a non-empty ASCII string"),
    ("model", "", r"metadata.model must be a non-empty ASCII string"),
    ("f_number", 0.0, r"metadata.f_number must be > 0 \[1\] and fit an Exif RATIONAL, got 0.0"),
    ("f_number", -2.8, r"metadata.f_number must be > 0"),
    ("f_number", float("nan"), r"metadata.f_number must be finite"),
    ("f_number", "f/4", r"metadata.f_number must be a real number"),
    ("focal_length_m", 0.0, r"metadata.focal_length_m must be > 0 \[m\]"),
    ("focal_length_m", 5e6, r"metadata.focal_length_m must be > 0 \[m\] and fit an Exif RATIONAL, got 5000000.0"),
    ("datetime_original", "2024:05:17 14:03:27", r"metadata.datetime_original must be \"YYYY-MM-DDTHH:MM:SS\""),
    ("datetime_original", "2024-05-17 14:03:27", r"metadata.datetime_original must be"),
    ("datetime_original", "2024-13-01T00:00:00", r"metadata.datetime_original must be"),
    ("datetime_original", "2024-5-7T14:03:27", r"metadata.datetime_original must be"),
    ("datetime_original", "2024-05-17T14:03:27Z", r"metadata.datetime_original must be"),
    ("exposure_program", 9, r"metadata.exposure_program must be in \[0, 8\]"),
    ("focal_plane_resolution_px_per_m", (2e5,), r"metadata.focal_plane_resolution_px_per_m must hold 2 numbers"),
    ("focal_plane_resolution_px_per_m", (2e5, 0.0), r"metadata.focal_plane_resolution_px_per_m entries must be > 0"),
    ("focal_plane_resolution_unit", "mm", r"metadata.focal_plane_resolution_unit must be one of \('inch', 'cm'\)"),
    ("body_serial_number", "", r"metadata.body_serial_number must be a non-empty ASCII string"),
    ("lens_model", "Objectif Zeiss Planar 50 mm \u00e9", r"metadata.lens_model must be a non-empty ASCII"),
]


@pytest.mark.parametrize(
    ("field", "value", "match"),
    BAD_METADATA,
    ids=[f"{field}={value!r}" for field, value, _ in BAD_METADATA],
)
def test_bad_metadata_raises(tmp_path, field, value, match):
    metadata = make_metadata(**{field: value})
    with pytest.raises(ValueError, match=match):
        encode_dng(np.zeros((64, 96), np.uint16), metadata)
    with pytest.raises(ValueError, match=match):
        write_dng(tmp_path / "bad.dng", np.zeros((64, 96), np.uint16), metadata)
    assert not (tmp_path / "bad.dng").exists()


def test_metadata_must_be_dng_metadata():
    with pytest.raises(ValueError, match="metadata must be a DngMetadata, got dict"):
        encode_dng(np.zeros((64, 96), np.uint16), {"cfa_pattern": "RGGB"})


# --- truncated files -----------------------------------------------------------


def test_truncated_pixel_data_raises_libraw_io_error_on_unpack(tmp_path):
    data = encode_dng(random_mosaic((64, 96), 16383), make_metadata())
    path = tmp_path / "half.dng"
    path.write_bytes(data[: len(data) // 2])
    with rawpy.imread(str(path)) as raw:  # the IFDs are intact, so it opens
        with pytest.raises(rawpy.LibRawIOError) as caught:
            raw.raw_image  # noqa: B018 (the property unpacks)
    assert isinstance(caught.value, rawpy.LibRawFatalError)
    assert isinstance(caught.value, rawpy.LibRawError)


@pytest.mark.parametrize("keep", [8, 100])
def test_truncated_ifd_raises_libraw_io_error_on_open(tmp_path, keep):
    data = encode_dng(random_mosaic((64, 96), 16383), make_metadata())
    path = tmp_path / "stub.dng"
    path.write_bytes(data[:keep])
    with pytest.raises(rawpy.LibRawIOError):
        rawpy.imread(str(path))
