"""The picture of the mock ONVIF camera (`firmware_bridge.mock.onvif_camera`): the virtual camera's view.

The mock's optical head knows its pose as (pan_deg, tilt_deg, magnification); `optical_picture(spec)`
returns the renderer it calls for each snapshot, a `VirtualPTZCamera` of the `sim:` scene whose truth
lens is `hfov` wide at 1x and zooms by the magnification asked (a linear zoom table of 100 units per
1x, only a way to hand the magnification over: the mock's own curve lives in its `Geometry`).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2

from edge.geometry import CameraModel, linear_zoom_table
from edge.sim.virtual_camera import VirtualPTZCamera

UNITS_PER_X = 100.0  # zoom units of the renderer per 1x: zoom_units = (magnification - 1) * 100


def optical_picture(spec: str = "sim:generate?seed=3", *, width: int = 320, height: int = 240,
                    hfov_deg: float = 58.0, mag_max: float = 12.0, quality: int = 92,
                    ) -> Callable[[float, float, float], bytes]:
    """A `picture(pan_deg, tilt_deg, magnification) -> JPEG bytes` for the mock camera. `spec` is a
    `sim:` source without camera keys (the lens is given here)."""
    lens = CameraModel(hfov_deg=hfov_deg, width_px=width, height_px=height,
                       zoom_table=linear_zoom_table(UNITS_PER_X, UNITS_PER_X * (mag_max - 1.0)))
    camera = VirtualPTZCamera.from_spec(spec, camera=lens)

    def picture(pan_deg: float, tilt_deg: float, magnification: float) -> bytes:
        image = camera.render((pan_deg, tilt_deg, (magnification - 1.0) * UNITS_PER_X))
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("the JPEG encoder failed")
        return jpeg.tobytes()

    picture.camera = camera  # type: ignore[attr-defined]  # tests read the truth lens and scene from it
    return picture
