"""formats.raw_metadata on DNGs written with the EXIF tags a real camera writes (data_synth.dng).

Values read back exactly (the exposure as its rational); files whose LibRaw and EXIF values disagree
(crafted by retagging an IFD0 entry that LibRaw reads after the EXIF IFD) are refused; missing,
non-RAW, truncated and exposure-less files give one-line RawFileErrors naming the file, with
nothing on stderr and no file left open.
"""

from __future__ import annotations

import dataclasses
import fractions
import os
import struct
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

import formats.raw_metadata as raw_metadata
from data_synth.dng import DngMetadata, encode_dng, write_dng
from data_synth.tiff import write_linear_tiff
from formats.raw_metadata import RawFileError, RawMetadata, read_raw_metadata, read_raw_mosaic

COLOR_MATRIX = (0.9, -0.3, -0.1, -0.4, 1.2, 0.2, -0.05, 0.15, 0.6)
SHAPE = (24, 34)  # px, above LibRaw's 22 x 22 minimum
PITCH_M = 4.88e-6  # m, a Nikon D5100's pixel pitch
TAG_EXPOSURE_TIME = 33434
TAG_DEFAULT_SCALE = 50718  # IFD0, RATIONAL x2 = 1/1, 1/1, after the EXIF pointer (34665)
TAG_MAKE = 271  # IFD0, ASCII, before the EXIF pointer
TAG_UNKNOWN = 33435  # no Exif or TIFF tag: what a "removed" tag becomes
RATIONAL, SRATIONAL = 5, 10


def camera_metadata(**changes) -> DngMetadata:
    """A Nikon D5100-like frame: the tags its NEF carries, in a DNG."""
    base = DngMetadata(
        cfa_pattern="RGGB",
        black_level=150,
        white_level=16383,
        exposure_time_s=fractions.Fraction(1, 250),
        iso=800,
        color_matrix1=COLOR_MATRIX,
        as_shot_neutral=(0.45, 1.0, 0.8),
        make="NIKON CORPORATION",
        model="NIKON D5100",
        unique_camera_model="Nikon D5100",
        f_number=2.8,
        focal_length_m=0.035,
        datetime_original="2024-05-17T14:03:27",
        exposure_program=1,
        focal_plane_resolution_px_per_m=(1 / PITCH_M, 1 / PITCH_M),
        body_serial_number="6012345",
        lens_model="AF-S DX Nikkor 35mm f/1.8G",
    )
    return dataclasses.replace(base, **changes)


def mosaic(shape=SHAPE, seed=0, white_level=16383) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, white_level, shape, dtype=np.uint16, endpoint=True)


def write(tmp_path, metadata, name="photo.dng", shape=SHAPE) -> Path:
    path = tmp_path / name
    write_dng(path, mosaic(shape, white_level=metadata.white_level), metadata)
    return path


def entry_offset(data, ifd_offset, tag) -> int:
    """Byte offset of the 12-byte IFD entry for ``tag``."""
    (count,) = struct.unpack_from("<H", data, ifd_offset)
    for i in range(count):
        offset = ifd_offset + 2 + 12 * i
        if struct.unpack_from("<H", data, offset)[0] == tag:
            return offset
    raise KeyError(tag)


def exif_offset(data) -> int:
    return struct.unpack_from("<I", data, entry_offset(data, 8, 34665) + 8)[0]


def value_offset(data, ifd_offset, tag) -> int:
    """Where an out-of-line value (a RATIONAL) of ``tag`` lies."""
    return struct.unpack_from("<I", data, entry_offset(data, ifd_offset, tag) + 8)[0]


def retag(data, ifd_offset, old_tag, new_tag, field_type, count=1) -> bytearray:
    """``data`` with one entry's tag, type and count replaced (the value field kept)."""
    out = bytearray(data)
    struct.pack_into("<HHI", out, entry_offset(out, ifd_offset, old_tag), new_tag, field_type, count)
    return out


def assert_one_line(error, path):
    text = str(error.value)
    assert "\n" not in text
    assert text.startswith(f"{path}: ")


def open_descriptors() -> int:
    return len(os.listdir("/proc/self/fd"))


# --- what is read ---------------------------------------------------------------


def test_a_camera_frame_reads_back_exactly(tmp_path):
    path = write(tmp_path, camera_metadata(make="NIKON CORPORATION ", model=" NIKON D5100"))
    meta = read_raw_metadata(path)
    assert isinstance(meta, RawMetadata)
    assert meta.path == str(path)
    assert (meta.make, meta.model) == ("NIKON CORPORATION", "NIKON D5100")  # stripped
    assert meta.exposure_time == fractions.Fraction(1, 250)
    assert isinstance(meta.exposure_time, fractions.Fraction)
    assert meta.exposure_time_s == 0.004
    assert meta.iso == 800
    assert meta.f_number == 2.8  # FNumber 14/5 (= 28/10)
    assert meta.focal_length_m == 0.035
    assert meta.datetime_original == "2024-05-17T14:03:27"
    assert meta.exposure_program == 1
    assert meta.lens_model == "AF-S DX Nikkor 35mm f/1.8G"
    assert meta.body_serial_number == "6012345"
    assert (meta.height_px, meta.width_px) == SHAPE
    assert meta.cfa_pattern == "RGGB"
    assert meta.black_level_dn == (150, 150, 150, 150)
    assert meta.white_level_dn == 16383
    x_res, y_res = meta.focal_plane_resolution_px_per_m
    assert x_res == pytest.approx(1 / PITCH_M, rel=1e-9) and y_res == pytest.approx(1 / PITCH_M, rel=1e-9)
    width_m, height_m = meta.sensor_size_m()
    assert width_m == pytest.approx(SHAPE[1] * PITCH_M, rel=1e-9)
    assert height_m == pytest.approx(SHAPE[0] * PITCH_M, rel=1e-9)
    assert meta.sensor_size_m(4928, 3264) == pytest.approx((4928 * PITCH_M, 3264 * PITCH_M), rel=1e-9)
    with pytest.raises(dataclasses.FrozenInstanceError):
        meta.iso = 100


@pytest.mark.parametrize(
    "exposure",
    [fractions.Fraction(1, 8000), fractions.Fraction(1, 3), fractions.Fraction(30), fractions.Fraction(1, 250),
     fractions.Fraction(13, 10), fractions.Fraction(1, 125)],
    ids=str,
)
@pytest.mark.parametrize("iso", [100, 6400])
def test_exposure_is_the_exact_rational_and_iso_the_integer(tmp_path, exposure, iso):
    meta = read_raw_metadata(write(tmp_path, camera_metadata(exposure_time_s=exposure, iso=iso)))
    assert meta.exposure_time == exposure
    assert meta.exposure_time_s == float(exposure)
    assert meta.iso == iso and isinstance(meta.iso, int)


@pytest.mark.parametrize("exposure_s", [1 / 8000, 1 / 3, 30.0, 2.5e-3])
def test_a_float_exposure_reads_back_as_its_ratio(tmp_path, exposure_s):
    meta = read_raw_metadata(write(tmp_path, camera_metadata(exposure_time_s=exposure_s)))
    assert meta.exposure_time == fractions.Fraction(exposure_s).limit_denominator(10_000)
    assert meta.exposure_time_s == pytest.approx(exposure_s, rel=1e-15)


@pytest.mark.parametrize(("f_number", "focal_length_m"), [(4.0, 0.05), (1.4, 0.0185), (22.0, 0.2), (5.6, 0.105)])
def test_f_number_and_focal_length(tmp_path, f_number, focal_length_m):
    meta = read_raw_metadata(write(tmp_path, camera_metadata(f_number=f_number, focal_length_m=focal_length_m)))
    assert meta.f_number == f_number
    assert meta.focal_length_m == focal_length_m


@pytest.mark.parametrize("unit", ["cm", "inch"])
def test_focal_plane_resolution_in_either_exif_unit(tmp_path, unit):
    metadata = camera_metadata(focal_plane_resolution_px_per_m=(2.0e5, 2.5e5), focal_plane_resolution_unit=unit)
    meta = read_raw_metadata(write(tmp_path, metadata))
    assert meta.focal_plane_resolution_px_per_m == pytest.approx((2.0e5, 2.5e5), rel=1e-12)
    assert meta.sensor_size_m() == pytest.approx((SHAPE[1] / 2.0e5, SHAPE[0] / 2.5e5), rel=1e-12)


@pytest.mark.parametrize(("code", "unit_m"), [(2, 0.0254), (3, 0.01), (4, 1e-3), (5, 1e-6), (1, None), (7, None)])
def test_focal_plane_resolution_unit_codes(tmp_path, code, unit_m):
    data = bytearray(encode_dng(mosaic(), camera_metadata()))
    unit_entry = entry_offset(data, exif_offset(data), 41488)
    struct.pack_into("<H", data, unit_entry + 8, code)
    path = tmp_path / "unit.dng"
    path.write_bytes(data)
    resolution = read_raw_metadata(path).focal_plane_resolution_px_per_m
    if unit_m is None:  # 1 = "no absolute unit", 7 = no unit at all
        assert resolution is None
    else:
        per_unit = fractions.Fraction(*struct.unpack_from("<II", data, value_offset(data, exif_offset(data), 41486)))
        assert resolution[0] == pytest.approx(float(per_unit) / unit_m, rel=1e-12)


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
@pytest.mark.parametrize("shape", [(22, 22), (24, 130), (130, 24)])
def test_mosaic_shape_cfa_and_levels(tmp_path, pattern, shape):
    metadata = camera_metadata(cfa_pattern=pattern, black_level=0, white_level=4095)
    frame = mosaic(shape, seed=shape[1], white_level=4095)
    path = tmp_path / "frame.dng"
    write_dng(path, frame, metadata)
    read, meta = read_raw_mosaic(path)
    assert read.dtype == np.uint16 and read.shape == shape and read.flags.writeable and read.flags.owndata
    np.testing.assert_array_equal(read, frame)
    assert (meta.height_px, meta.width_px) == shape
    assert meta.cfa_pattern == pattern
    assert meta.black_level_dn == (0, 0, 0, 0)
    assert meta.white_level_dn == 4095
    assert meta == read_raw_metadata(path)


def test_a_dng_with_only_the_required_tags(tmp_path):
    minimal = DngMetadata(cfa_pattern="GBRG", black_level=64, white_level=4095, exposure_time_s=1 / 60, iso=100,
                          color_matrix1=COLOR_MATRIX, as_shot_neutral=(0.5, 1.0, 0.7))
    meta = read_raw_metadata(write(tmp_path, minimal))
    assert (meta.make, meta.model) == ("shadowfit", "synthetic")
    assert meta.exposure_time == fractions.Fraction(1, 60) and meta.iso == 100
    assert meta.f_number is None and meta.focal_length_m is None
    assert meta.datetime_original is None and meta.exposure_program is None
    assert meta.focal_plane_resolution_px_per_m is None and meta.sensor_size_m() is None
    assert meta.lens_model is None and meta.body_serial_number is None


def test_path_like_and_str_paths_read_alike(tmp_path):
    path = write(tmp_path, camera_metadata())
    assert read_raw_metadata(str(path)) == read_raw_metadata(path)


def test_blank_and_malformed_dates_read_as_none(tmp_path):
    data = bytearray(encode_dng(mosaic(), camera_metadata()))
    where = value_offset(data, exif_offset(data), 36867)  # DateTimeOriginal, 20 bytes
    for text in (b"    :  :     :  :  \0", b"0000:00:00 00:00:00\0"):  # unset camera clocks
        data[where:where + 20] = text
        path = tmp_path / "date.dng"
        path.write_bytes(data)
        assert read_raw_metadata(path).datetime_original is None


def test_without_exif_values_come_from_libraw(tmp_path, monkeypatch):
    # What a RAF or CRW gives: no TIFF structure for exifread, LibRaw's float32 values only.
    path = write(tmp_path, camera_metadata(exposure_time_s=fractions.Fraction(1, 3)))
    monkeypatch.setattr(raw_metadata, "_read_exif", lambda name: {})
    meta = read_raw_metadata(path)
    assert (meta.make, meta.model, meta.datetime_original) == ("", "", None)
    assert meta.exposure_time == fractions.Fraction(float(np.float32(1 / 3)))  # the float32, not 1/3
    assert meta.exposure_time_s == pytest.approx(1 / 3, rel=1e-7)
    assert meta.iso == 800
    assert meta.f_number == pytest.approx(2.8, rel=1e-7)
    assert meta.focal_length_m == pytest.approx(0.035, rel=1e-7)
    assert meta.lens_model == "AF-S DX Nikkor 35mm f/1.8G"  # LibRaw reads LensModel too


# --- disagreements ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tag", "match"),
    [
        (TAG_EXPOSURE_TIME, r"LibRaw's exposure time 1\.0 s disagrees with EXIF ExposureTime 1/250 s"),
        (33437, r"LibRaw's f-number 1 disagrees with EXIF FNumber 2\.8"),
        (37386, r"LibRaw's focal length 1 mm disagrees with EXIF FocalLength 35 mm"),
    ],
    ids=["exposure", "f_number", "focal_length"],
)
def test_libraw_and_exif_disagreeing_are_refused(tmp_path, tag, match):
    # DefaultScale (1/1, 1/1), after the EXIF pointer in IFD0, retagged: LibRaw reads the IFD0 value
    # last and keeps 1; exifread keeps the EXIF IFD's.
    data = retag(encode_dng(mosaic(), camera_metadata()), 8, TAG_DEFAULT_SCALE, tag, RATIONAL)
    path = tmp_path / "inconsistent.dng"
    path.write_bytes(data)
    with pytest.raises(RawFileError, match=match) as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)


def test_two_exposure_times_in_the_file_are_refused(tmp_path):
    # Make (before the EXIF pointer) retagged as an IFD0 ExposureTime: LibRaw then reads the EXIF
    # IFD's 1/250 last and agrees with it, but the file holds a second, different value.
    data = retag(encode_dng(mosaic(), camera_metadata()), 8, TAG_MAKE, TAG_EXPOSURE_TIME, RATIONAL)
    path = tmp_path / "two.dng"
    path.write_bytes(data)
    with pytest.raises(RawFileError, match=r"two exposure times, EXIF ExposureTime 1/250 s and IFD0 ExposureTime"):
        read_raw_metadata(path)


# --- bad files ------------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = tmp_path / "photos" / "IMG_0001.dng"
    with pytest.raises(RawFileError, match=r"IMG_0001\.dng: no such file$") as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)
    assert isinstance(caught.value, ValueError)


def test_relative_path_is_named_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RawFileError) as caught:
        read_raw_metadata("photos/IMG_0001.dng")
    assert str(caught.value) == "photos/IMG_0001.dng: no such file"


def test_a_directory(tmp_path):
    with pytest.raises(RawFileError, match="is a directory") as caught:
        read_raw_metadata(tmp_path)
    assert_one_line(caught, tmp_path)


def _jpeg(path):
    iio.imwrite(path, mosaic((32, 48), white_level=255).astype(np.uint8), extension=".jpg")


def _png(path):
    iio.imwrite(path, np.zeros((32, 48, 3), np.uint8), extension=".png")


def _random(path):
    path.write_bytes(np.random.default_rng(1).bytes(5000))


def _text(path):
    path.write_text("exposure_time_s = 0.004\n" * 200)


def _empty(path):
    path.write_bytes(b"")


@pytest.mark.parametrize(
    ("name", "make"),
    [("photo.jpg", _jpeg), ("photo.png", _png), ("random.dng", _random), ("notes.txt", _text), ("empty.nef", _empty)],
    ids=["jpeg", "png", "random_bytes", "text", "empty"],
)
def test_not_a_raw_image(tmp_path, capfd, name, make):
    path = tmp_path / name
    make(path)
    before = open_descriptors()
    with pytest.raises(RawFileError, match=r": not a RAW image LibRaw can read \(LibRaw\w+Error: .+\)$") as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)
    assert open_descriptors() == before
    assert capfd.readouterr() == ("", "")


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.999])
def test_truncated_dng(tmp_path, capfd, keep):
    data = encode_dng(mosaic((256, 384)), camera_metadata())
    path = tmp_path / "cut.dng"
    path.write_bytes(data[: int(len(data) * keep)])
    before = open_descriptors()
    with pytest.raises(RawFileError, match=r"not a RAW image LibRaw can read \(LibRawIOError: .*"
                                           r"; LibRaw: Unexpected end of file\)$") as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)
    assert open_descriptors() == before
    # LibRaw's "<file>: Unexpected end of file" went into the message, not onto the terminal.
    assert capfd.readouterr() == ("", "")


@pytest.mark.parametrize("keep", [8, 100])
def test_dng_cut_inside_its_ifds(tmp_path, keep):
    path = tmp_path / "stub.dng"
    path.write_bytes(encode_dng(mosaic(), camera_metadata())[:keep])
    with pytest.raises(RawFileError, match="not a RAW image LibRaw can read") as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)


def test_a_plain_linear_tiff_has_no_exposure(tmp_path):
    # LibRaw decodes a grey 16-bit TIFF as an RGGB mosaic (dcraw's generic TIFF); no exposure refuses it.
    path = tmp_path / "frame.tiff"
    write_linear_tiff(path, mosaic((32, 48)))
    with pytest.raises(RawFileError, match=r"frame\.tiff: no exposure time in the file") as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)


def test_a_dng_without_exposure_time(tmp_path):
    data = encode_dng(mosaic(), camera_metadata())
    data = retag(data, exif_offset(data), TAG_EXPOSURE_TIME, TAG_UNKNOWN, RATIONAL)
    path = tmp_path / "no_exposure.dng"
    path.write_bytes(data)
    with pytest.raises(RawFileError, match=r"no_exposure\.dng: no exposure time in the file \(no EXIF ExposureTime, "
                                           r"and LibRaw reports none\)$") as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)


@pytest.mark.parametrize(
    ("numerator", "denominator", "field_type", "match"),
    [
        (0, 250, RATIONAL, r"exposure time must be > 0 s, got 0 s \(EXIF ExposureTime 0\)"),
        (2**32 - 1, 250, SRATIONAL, r"exposure time must be > 0 s, got -0\.004 s \(EXIF ExposureTime -1/250\)"),
        (1, 0, RATIONAL, r"EXIF ExposureTime 1/0 is not a number"),
    ],
    ids=["zero", "negative", "zero_denominator"],
)
def test_zero_negative_and_undefined_exposures(tmp_path, numerator, denominator, field_type, match):
    data = encode_dng(mosaic(), camera_metadata())
    exif = exif_offset(data)
    data = retag(data, exif, TAG_EXPOSURE_TIME, TAG_EXPOSURE_TIME, field_type)
    struct.pack_into("<II", data, value_offset(data, exif, TAG_EXPOSURE_TIME), numerator, denominator)
    path = tmp_path / "bad_exposure.dng"
    path.write_bytes(data)
    with pytest.raises(RawFileError, match=match) as caught:
        read_raw_metadata(path)
    assert_one_line(caught, path)


def test_no_descriptor_is_left_open(tmp_path):
    path = write(tmp_path, camera_metadata())
    read_raw_metadata(path)  # imports rawpy and exifread, which may open files of their own once
    before = open_descriptors()
    for _ in range(5):
        read_raw_metadata(path)
        read_raw_mosaic(path)
    assert open_descriptors() == before


def test_stderr_still_works_after_a_read(tmp_path, capfd):
    path = tmp_path / "cut.dng"
    path.write_bytes(encode_dng(mosaic((256, 384)), camera_metadata())[:5000])
    with pytest.raises(RawFileError):
        read_raw_metadata(path)
    os.write(2, b"after\n")
    print("printed", file=sys.stderr)
    assert capfd.readouterr().err == "after\nprinted\n"



def libraw_reporting(monkeypatch, **values):
    """Make LibRaw's side report ``values`` (e.g. iso=400.0) instead of what it read."""
    original = raw_metadata._libraw_values

    def patched(rawpy, name, with_mosaic):
        return {**original(rawpy, name, with_mosaic), **values}

    monkeypatch.setattr(raw_metadata, "_libraw_values", patched)


def test_iso_disagreement_is_refused(tmp_path, monkeypatch):
    # LibRaw reads ISO only from the EXIF IFD, so no byte patch separates the two readers: LibRaw's
    # side is replaced instead.
    path = write(tmp_path, camera_metadata(iso=800))
    libraw_reporting(monkeypatch, iso=400.0)
    with pytest.raises(RawFileError, match=r"LibRaw's ISO speed 400 disagrees with EXIF ISOSpeedRatings 800$"):
        read_raw_metadata(path)


@pytest.mark.parametrize(("libraw_iso", "expected"), [(102400.0, 102400), (0.0, 65535), (51200.0, 65535)])
def test_saturated_exif_iso_yields_to_a_larger_libraw_iso(tmp_path, monkeypatch, libraw_iso, expected):
    path = write(tmp_path, camera_metadata(iso=65535))  # Exif: "65535 or more"
    libraw_reporting(monkeypatch, iso=libraw_iso)
    assert read_raw_metadata(path).iso == expected


def test_libraw_complaints_on_a_successful_read_refuse_the_file(tmp_path, monkeypatch, capfd):
    path = write(tmp_path, camera_metadata())
    original = raw_metadata._libraw_values

    def complaining(rawpy, name, with_mosaic):
        found = original(rawpy, name, with_mosaic)
        os.write(2, f"{name}: data corrupted at 1234\n".encode())  # what LibRaw's data callback prints
        return found

    monkeypatch.setattr(raw_metadata, "_libraw_values", complaining)
    with pytest.raises(RawFileError, match=r"photo\.dng: LibRaw reported damaged data \(data corrupted at 1234\)$"):
        read_raw_metadata(path)
    assert capfd.readouterr().err == ""
