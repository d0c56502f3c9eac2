"""Small SPICE kernels written from known geometry, with spiceypy's own writers (nothing downloaded).

:func:`write_kernels` turns frames of the generator's geometry (body-to-camera ``R``, ``t`` and the sun
vector in camera coordinates, ``coffee.data.generate``) into a meta-kernel that
:class:`~coffee.mission.spice.SpiceGeometry` reads back: a leapseconds kernel, an FK (the body's fixed
frame, the spacecraft's CK frame and the camera's TK frame turned from it), a text PCK (the body spinning
about a tilted pole), an IK (the camera), an SCLK, an SPK (sun and spacecraft relative to the body, type
9) and a CK (the spacecraft's attitude, type 3). Each state is a node of its segment, so SPICE gives the
geometry back exactly at the frames' times. The tests and the worked example of docs/mission.md use it.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["LEAPSECONDS", "SyntheticMission", "write_kernels"]

# The leap seconds to 2017-01-01 (naif0012.tls holds the same values).
LEAPSECONDS = """KPL/LSK
\\begindata
DELTET/DELTA_T_A = 32.184
DELTET/K = 1.657D-3
DELTET/EB = 1.671D-2
DELTET/M = ( 6.239996D0 1.99096871D-7 )
DELTET/DELTA_AT = ( 10, @1972-JAN-1 11, @1972-JUL-1 12, @1973-JAN-1 13, @1974-JAN-1 14, @1975-JAN-1
                    15, @1976-JAN-1 16, @1977-JAN-1 17, @1978-JAN-1 18, @1979-JAN-1 19, @1980-JAN-1
                    20, @1981-JUL-1 21, @1982-JUL-1 22, @1983-JUL-1 23, @1985-JUL-1 24, @1988-JAN-1
                    25, @1990-JAN-1 26, @1991-JAN-1 27, @1992-JUL-1 28, @1993-JUL-1 29, @1994-JUL-1
                    30, @1996-JAN-1 31, @1997-JUL-1 32, @1999-JAN-1 33, @2006-JAN-1 34, @2009-JAN-1
                    35, @2012-JUL-1 36, @2015-JUL-1 37, @2017-JAN-1 )
\\begintext
"""

_AU_KM = 149_597_870.7


@dataclass(frozen=True)
class SyntheticMission:
    """Names and codes of the kernels :func:`write_kernels` writes.

    Attributes:
        target, target_id: the body.
        spacecraft_id: the spacecraft (its CK frame is ``spacecraft_id * 1000``).
        camera, camera_id: the camera's frame (OpenCV axes) and its code (the IK's ``INS<id>_``).
        body_frame: the body-fixed frame.
        spacecraft_frame: the spacecraft's CK frame.
    """

    target: str = "COFFEEROCK"
    target_id: int = 2099999
    spacecraft_id: int = -999
    camera: str = "COFFEESC_NAVCAM"
    camera_id: int = -999100
    body_frame: str = "COFFEEROCK_FIXED"
    spacecraft_frame: str = "COFFEESC_SPACECRAFT"


def _vector(values: Sequence[float]) -> str:
    return "( " + " ".join(f"{float(v):.17g}" for v in values) + " )"


def write_kernels(
    folder: str | Path,
    utc: Sequence[str],
    R: Sequence[np.ndarray],
    t: Sequence[np.ndarray],
    sun: Sequence[np.ndarray],
    K: np.ndarray,
    image_size: tuple[int, int],
    dist: Sequence[float] | None = None,
    km_per_unit: float = 1.0,
    names: SyntheticMission | None = None,
) -> Path:
    """Write kernels whose geometry at each ``utc[i]`` is frame i's, and the meta-kernel that loads them.

    Args:
        folder: where the kernels go (created).
        utc: (F,) UTC times of the frames, increasing.
        R: (F,) (3,3) body-to-camera rotations, ``X_cam = R @ X_body + t``.
        t: (F,) (3,) the body's origin in camera coordinates, in units of ``km_per_unit`` km.
        sun: (F,) (3,) vectors towards the sun in camera coordinates (the sun is put 1 au from the body).
        K: (3,3) pinhole intrinsics of the camera (square pixels written as 10 micrometres).
        image_size: (H, W).
        dist: the camera's OpenCV distortion (``k1 k2 p1 p2 [k3]``) for the IK, or None.
        km_per_unit: kilometres per unit of ``t``.
        names: the body, spacecraft and frame names (default :class:`SyntheticMission`).

    Returns:
        The meta-kernel's path (``folder / "mission.tm"``).
    """
    sp = importlib.import_module("spiceypy")
    n = names or SyntheticMission()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not (len(utc) == len(R) == len(t) == len(sun)) or len(utc) < 1:
        raise ValueError(f"need one R, t and sun per time, got {len(utc)}, {len(R)}, {len(t)}, {len(sun)}")
    sc, cam, body = n.spacecraft_id, n.camera_id, n.target_id
    ck_frame = sc * 1000
    pixel_um = 10.0
    H, W = image_size
    (folder / "leapseconds.tls").write_text(LEAPSECONDS)
    (folder / "mission.tf").write_text(
        f"""KPL/FK
\\begindata
NAIF_BODY_NAME += ( '{n.target}' )
NAIF_BODY_CODE += ( {body} )
NAIF_BODY_NAME += ( 'COFFEESC' )
NAIF_BODY_CODE += ( {sc} )
OBJECT_{body}_FRAME = '{n.body_frame}'
FRAME_{n.body_frame} = {body * 10}
FRAME_{body * 10}_NAME = '{n.body_frame}'
FRAME_{body * 10}_CLASS = 2
FRAME_{body * 10}_CLASS_ID = {body}
FRAME_{body * 10}_CENTER = {body}
FRAME_{n.spacecraft_frame} = {ck_frame}
FRAME_{ck_frame}_NAME = '{n.spacecraft_frame}'
FRAME_{ck_frame}_CLASS = 3
FRAME_{ck_frame}_CLASS_ID = {ck_frame}
FRAME_{ck_frame}_CENTER = {sc}
CK_{ck_frame}_SCLK = {sc}
CK_{ck_frame}_SPK = {sc}
FRAME_{n.camera} = {cam}
FRAME_{cam}_NAME = '{n.camera}'
FRAME_{cam}_CLASS = 4
FRAME_{cam}_CLASS_ID = {cam}
FRAME_{cam}_CENTER = {sc}
TKFRAME_{cam}_RELATIVE = '{n.spacecraft_frame}'
TKFRAME_{cam}_SPEC = 'ANGLES'
TKFRAME_{cam}_UNITS = 'DEGREES'
TKFRAME_{cam}_AXES = ( 3, 1, 3 )
TKFRAME_{cam}_ANGLES = ( 90.0, 180.0, 0.0 )
\\begintext
"""
    )
    (folder / "body.tpc").write_text(
        f"""KPL/PCK
\\begindata
BODY{body}_RADII = ( 0.3 0.3 0.3 )
BODY{body}_POLE_RA = ( 86.6 0.0 0.0 )
BODY{body}_POLE_DEC = ( -65.1 0.0 0.0 )
BODY{body}_PM = ( 140.0 2011.1 0.0 )
\\begintext
"""
    )
    K = np.asarray(K, dtype=np.float64)
    ik = [
        "KPL/IK",
        "\\begindata",
        f"INS{cam}_FOCAL_LENGTH = ( {K[0, 0] * pixel_um * 1e-3:.17g} )",
        f"INS{cam}_PIXEL_SIZE = ( {pixel_um:.17g} {pixel_um * K[0, 0] / K[1, 1]:.17g} )",
        f"INS{cam}_CCD_CENTER = ( {K[0, 2]:.17g} {K[1, 2]:.17g} )",
        f"INS{cam}_PIXEL_SAMPLES = ( {int(W)} )",
        f"INS{cam}_PIXEL_LINES = ( {int(H)} )",
    ]
    if dist is not None:
        ik.append(f"INS{cam}_OPENCV_DISTORTION = {_vector(dist)}")
    (folder / "camera.ti").write_text("\n".join([*ik, "\\begintext", ""]))
    (folder / "coffeesc.tsc").write_text(
        f"""KPL/SCLK
\\begindata
SCLK_KERNEL_ID = ( @2000-01-01/00:00:00 )
SCLK_DATA_TYPE_{-sc} = ( 1 )
SCLK01_TIME_SYSTEM_{-sc} = ( 1 )
SCLK01_N_FIELDS_{-sc} = ( 2 )
SCLK01_MODULI_{-sc} = ( 100000000000 1000 )
SCLK01_OFFSETS_{-sc} = ( 0 0 )
SCLK01_OUTPUT_DELIM_{-sc} = ( 1 )
SCLK_PARTITION_START_{-sc} = ( 0.0 )
SCLK_PARTITION_END_{-sc} = ( 99999999999999.0 )
SCLK01_COEFFICIENTS_{-sc} = ( 0.0 0.0 1.0 )
\\begintext
"""
    )
    text = ["leapseconds.tls", "mission.tf", "body.tpc", "camera.ti", "coffeesc.tsc"]
    for k in text:
        sp.furnsh(str(folder / k))
    try:
        et = np.array([sp.str2et(u) for u in utc], dtype=np.float64)
        if len(et) > 1 and not np.all(np.diff(et) > 0):
            raise ValueError("the frames' times must increase")
        sun_pos, sc_pos, cmat = [], [], []
        for e, R_i, t_i, s_i in zip(et, R, t, sun):
            R_i = np.asarray(R_i, dtype=np.float64)
            M = np.asarray(sp.pxform("J2000", n.body_frame, e))  # J2000 -> body
            s_i = np.asarray(s_i, dtype=np.float64)
            sun_pos.append(M.T @ R_i.T @ (s_i / np.linalg.norm(s_i)) * _AU_KM)
            sc_pos.append(M.T @ (-R_i.T @ np.asarray(t_i, dtype=np.float64).reshape(3)) * km_per_unit)
            cam_from_sc = np.asarray(sp.pxform(n.spacecraft_frame, n.camera, e))
            cmat.append(cam_from_sc.T @ R_i @ M)  # J2000 -> spacecraft
        if len(et) == 1:  # a segment needs two nodes
            et = np.array([et[0], et[0] + 1.0])
            sun_pos, sc_pos, cmat = sun_pos * 2, sc_pos * 2, cmat * 2
        spk = folder / "mission.bsp"
        spk.unlink(missing_ok=True)
        handle = sp.spkopn(str(spk), "COFFEE", 0)
        for who, pos in ((10, sun_pos), (sc, sc_pos)):
            states = np.concatenate([np.asarray(pos), np.zeros((len(pos), 3))], 1)
            sp.spkw09(handle, who, body, "J2000", et[0], et[-1], f"COFFEE {who}", 1, len(et), states, et)
        sp.spkcls(handle)
        ticks = np.array([sp.sce2c(sc, e) for e in et], dtype=np.float64)
        quats = np.array([sp.m2q(c) for c in cmat])
        ck = folder / "mission.bc"
        ck.unlink(missing_ok=True)
        handle = sp.ckopn(str(ck), "COFFEE", 0)
        sp.ckw03(handle, ticks[0], ticks[-1], ck_frame, "J2000", False, "COFFEE attitude", len(ticks), ticks,
                 quats, np.zeros((len(ticks), 3)), 1, ticks[:1])  # fmt: skip
        sp.ckcls(handle)
    finally:
        for k in text:
            sp.unload(str(folder / k))
    meta = folder / "mission.tm"
    kernels = [*text, "mission.bsp", "mission.bc"]
    meta.write_text(
        "KPL/MK\n\\begindata\n"
        f"PATH_VALUES = ( '{folder.resolve()}' )\nPATH_SYMBOLS = ( 'K' )\n"
        "KERNELS_TO_LOAD = (\n" + "\n".join(f"  '$K/{k}'" for k in kernels) + "\n)\n\\begintext\n"
    )
    return meta
