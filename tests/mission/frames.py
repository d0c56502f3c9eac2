"""Mission frames written the way archives write them (FITS, PDS4, PDS3), for the tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

PDS4_LABEL = """<?xml version="1.0" encoding="UTF-8"?>
<Product_Observational xmlns="http://pds.nasa.gov/pds4/pds/v1" xmlns:img="http://pds.nasa.gov/pds4/img/v1">
  <Identification_Area>
    <logical_identifier>urn:nasa:pds:coffee:test:{stem}</logical_identifier>
    <version_id>1.0</version_id>
    <title>COFFEE test frame</title>
    <information_model_version>1.15.0.0</information_model_version>
    <product_class>Product_Observational</product_class>
  </Identification_Area>
  <Observation_Area>
    <Time_Coordinates>
      <start_date_time>{time}</start_date_time>
      <stop_date_time>{time}</stop_date_time>
    </Time_Coordinates>
    <Discipline_Area>
      <img:Exposure><img:exposure_duration unit="ms">{exposure_ms}</img:exposure_duration></img:Exposure>
    </Discipline_Area>
  </Observation_Area>
  <File_Area_Observational>
    <File><file_name>{data}</file_name></File>
    <Array_2D_Image>
      <offset unit="byte">0</offset>
      <axes>2</axes>
      <axis_index_order>Last Index Fastest</axis_index_order>
      <Element_Array>
        <data_type>{dtype}</data_type>
        <scaling_factor>{scale}</scaling_factor>
        <value_offset>{offset}</value_offset>
      </Element_Array>
      <Axis_Array><axis_name>Line</axis_name><elements>{h}</elements><sequence_number>1</sequence_number></Axis_Array>
      <Axis_Array><axis_name>Sample</axis_name><elements>{w}</elements><sequence_number>2</sequence_number></Axis_Array>
    </Array_2D_Image>
  </File_Area_Observational>
</Product_Observational>
"""


def write_fits(
    path: Path, a16: np.ndarray, form: str, exposure_s: float = 0.25, time: str | None = None
) -> Path:
    """``a16`` (H,W) uint16 as FITS: ``u16`` (int16 + BZERO 32768), ``s16`` (int16 with BSCALE 2 holding
    a16 / 2 rounded: even values only), ``f32`` (a16 / 65535 as 32-bit floats in the first extension)."""
    from astropy.io import fits

    if form == "u16":
        hdul = fits.HDUList([fits.PrimaryHDU(a16)])  # astropy stores uint16 as int16, BZERO = 32768
    elif form == "s16":
        hdu = fits.PrimaryHDU(a16.astype(np.float64))
        hdu.scale("int16", bscale=2.0, bzero=32768.0)
        hdul = fits.HDUList([hdu])
    elif form == "f32":
        hdul = fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU((a16 / 65535.0).astype(np.float32))])
    else:
        raise ValueError(form)
    hdul[0].header["EXPTIME"] = exposure_s
    if time is not None:
        hdul[0].header["DATE-OBS"] = time
    hdul.writeto(path, overwrite=True)
    return path


def write_pds4(
    folder: Path, stem: str, a16: np.ndarray, form: str, time: str = "2030-03-01T12:00:00Z"
) -> Path:
    """``a16`` as a PDS4 product: ``s16`` (SignedMSB2 with value_offset 32768) or ``f32`` (IEEE754MSBSingle
    of a16 / 65535). Returns the label."""
    if form == "s16":
        raw, dtype, scale, offset = (a16.astype(np.int32) - 32768).astype(">i2"), "SignedMSB2", 1, 32768
    elif form == "f32":
        raw, dtype, scale, offset = (a16 / 65535.0).astype(">f4"), "IEEE754MSBSingle", 1, 0
    else:
        raise ValueError(form)
    data = folder / f"{stem}.img"
    data.write_bytes(raw.tobytes())
    label = folder / f"{stem}.xml"
    h, w = a16.shape
    fields = {"stem": stem, "time": time, "exposure_ms": 12.5, "data": data.name, "dtype": dtype}
    label.write_text(PDS4_LABEL.format(**fields, scale=scale, offset=offset, h=h, w=w))
    return label


def write_pds3(folder: Path, stem: str, a16: np.ndarray) -> Path:
    """``a16`` as a PDS3 image with a detached label (MSB unsigned 16-bit). Returns the label."""
    data = folder / f"{stem}.img"
    data.write_bytes(a16.astype(">u2").tobytes())
    h, w = a16.shape
    label = folder / f"{stem}.lbl"
    label.write_text(
        "PDS_VERSION_ID = PDS3\r\nRECORD_TYPE = FIXED_LENGTH\r\n"
        f"RECORD_BYTES = {2 * w}\r\nFILE_RECORDS = {h}\r\n"
        f'^IMAGE = "{data.name}"\r\nSTART_TIME = 2030-03-01T12:00:00.000\r\n'
        "EXPOSURE_DURATION = 12.5 <MS>\r\n"
        f"OBJECT = IMAGE\r\n  LINES = {h}\r\n  LINE_SAMPLES = {w}\r\n"
        "  SAMPLE_TYPE = MSB_UNSIGNED_INTEGER\r\n  SAMPLE_BITS = 16\r\n"
        "  SCALING_FACTOR = 1.0\r\n  OFFSET = 0.0\r\nEND_OBJECT = IMAGE\r\nEND\r\n"
    )
    return label
