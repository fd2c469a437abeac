"""The mock ONVIF camera's answers: one function per operation, each returning the response body's XML.

The elements and their order follow the official schemas (onvif.xsd, devicemgmt.wsdl, media.wsdl,
ptz.wsdl; the tests validate every answer against them with XSD 1.1). Spaces are the generic ones
(`…/PositionGenericSpace` and friends): pan and tilt in [-1, 1], zoom in [0, 1], speeds in [0, 1].
Dispatch (`ANSWERS`) maps (service, operation) to a function of the camera and the request body.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any
from xml.sax.saxutils import escape, quoteattr

from firmware_bridge.mock.onvif_soap import SoapFault, child, duration_s, number, text, utc_datetime_xml

# The answers read the camera (`onvif_camera.MockOnvifCamera`: its `ptz`, `xaddr`, `services`, `utc_now`,
# `has_ptz`, `stream_url`, `moving_reports`); typed loosely, as that module imports this one.
MockOnvifCamera = Any
SPACE = "http://www.onvif.org/ver10/tptz/"
ABS_PT = SPACE + "PanTiltSpaces/PositionGenericSpace"
ABS_Z = SPACE + "ZoomSpaces/PositionGenericSpace"
REL_PT = SPACE + "PanTiltSpaces/TranslationGenericSpace"
REL_Z = SPACE + "ZoomSpaces/TranslationGenericSpace"
CONT_PT = SPACE + "PanTiltSpaces/VelocityGenericSpace"
CONT_Z = SPACE + "ZoomSpaces/VelocityGenericSpace"
SPEED_PT = SPACE + "PanTiltSpaces/GenericSpeedSpace"
SPEED_Z = SPACE + "ZoomSpaces/ZoomGenericSpeedSpace"
NODE = "ptz_node_1"
CONFIG = "ptz_config_1"
PTZ_PROFILE = "main"
PLAIN_PROFILE = "sub"  # a second profile without PTZ (the client must refuse it)


def _range(lo: float, hi: float) -> str:
    return f"<tt:Min>{lo:g}</tt:Min><tt:Max>{hi:g}</tt:Max>"


def _space2(uri: str, lo: float, hi: float, tag: str) -> str:
    return (f"<tt:{tag}><tt:URI>{uri}</tt:URI><tt:XRange>{_range(lo, hi)}</tt:XRange>"
            f"<tt:YRange>{_range(lo, hi)}</tt:YRange></tt:{tag}>")


def _space1(uri: str, lo: float, hi: float, tag: str) -> str:
    return f"<tt:{tag}><tt:URI>{uri}</tt:URI><tt:XRange>{_range(lo, hi)}</tt:XRange></tt:{tag}>"


def _spaces() -> str:
    """tt:PTZSpaces content, in the schema's order."""
    return (_space2(ABS_PT, -1, 1, "AbsolutePanTiltPositionSpace")
            + _space1(ABS_Z, 0, 1, "AbsoluteZoomPositionSpace")
            + _space2(REL_PT, -1, 1, "RelativePanTiltTranslationSpace")
            + _space1(REL_Z, -1, 1, "RelativeZoomTranslationSpace")
            + _space2(CONT_PT, -1, 1, "ContinuousPanTiltVelocitySpace")
            + _space1(CONT_Z, -1, 1, "ContinuousZoomVelocitySpace")
            + f"<tt:PanTiltSpeedSpace><tt:URI>{SPEED_PT}</tt:URI><tt:XRange>{_range(0, 1)}</tt:XRange>"
              f"</tt:PanTiltSpeedSpace>"
            + _space1(SPEED_Z, 0, 1, "ZoomSpeedSpace"))


def _vector(x: float, y: float, z: float, pt_space: str = ABS_PT, z_space: str = ABS_Z) -> str:
    return (f'<tt:PanTilt x="{x:.6f}" y="{y:.6f}" space="{pt_space}"/>'
            f'<tt:Zoom x="{z:.6f}" space="{z_space}"/>')


def _ptz_configuration(tag: str) -> str:
    return (f'<{tag} token="{CONFIG}"><tt:Name>PTZ</tt:Name><tt:UseCount>1</tt:UseCount>'
            f"<tt:NodeToken>{NODE}</tt:NodeToken>"
            f"<tt:DefaultAbsolutePantTiltPositionSpace>{ABS_PT}</tt:DefaultAbsolutePantTiltPositionSpace>"
            f"<tt:DefaultAbsoluteZoomPositionSpace>{ABS_Z}</tt:DefaultAbsoluteZoomPositionSpace>"
            f"<tt:DefaultRelativePanTiltTranslationSpace>{REL_PT}</tt:DefaultRelativePanTiltTranslationSpace>"
            f"<tt:DefaultRelativeZoomTranslationSpace>{REL_Z}</tt:DefaultRelativeZoomTranslationSpace>"
            f"<tt:DefaultContinuousPanTiltVelocitySpace>{CONT_PT}</tt:DefaultContinuousPanTiltVelocitySpace>"
            f"<tt:DefaultContinuousZoomVelocitySpace>{CONT_Z}</tt:DefaultContinuousZoomVelocitySpace>"
            f'<tt:DefaultPTZSpeed><tt:PanTilt x="1" y="1" space="{SPEED_PT}"/>'
            f'<tt:Zoom x="1" space="{SPEED_Z}"/></tt:DefaultPTZSpeed>'
            f"<tt:DefaultPTZTimeout>PT10S</tt:DefaultPTZTimeout>"
            f"<tt:PanTiltLimits><tt:Range><tt:URI>{ABS_PT}</tt:URI><tt:XRange>{_range(-1, 1)}</tt:XRange>"
            f"<tt:YRange>{_range(-1, 1)}</tt:YRange></tt:Range></tt:PanTiltLimits>"
            f"<tt:ZoomLimits><tt:Range><tt:URI>{ABS_Z}</tt:URI><tt:XRange>{_range(0, 1)}</tt:XRange>"
            f"</tt:Range></tt:ZoomLimits></{tag}>")


def _profile_token(body: Any) -> str:
    token = text(body, "ProfileToken")
    if token not in (PTZ_PROFILE, PLAIN_PROFILE):
        raise SoapFault(f"no profile {token!r}", ("ter:InvalidArgVal", "ter:NoProfile"))
    return token


def _ptz_profile(body: Any) -> None:
    if _profile_token(body) != PTZ_PROFILE:
        raise SoapFault("this profile has no PTZ configuration", ("ter:InvalidArgVal", "ter:NoPTZProfile"))


# ---- device service -------------------------------------------------------------------------------
def get_system_date_and_time(cam: MockOnvifCamera, body: Any) -> str:
    now = cam.utc_now()
    return ("<tds:GetSystemDateAndTimeResponse><tds:SystemDateAndTime><tt:DateTimeType>NTP</tt:DateTimeType>"
            "<tt:DaylightSavings>false</tt:DaylightSavings><tt:TimeZone><tt:TZ>UTC0</tt:TZ></tt:TimeZone>"
            f"<tt:UTCDateTime>{utc_datetime_xml(now)}</tt:UTCDateTime></tds:SystemDateAndTime>"
            "</tds:GetSystemDateAndTimeResponse>")


def get_services(cam: MockOnvifCamera, body: Any) -> str:
    services = "".join(
        f"<tds:Service><tds:Namespace>{ns}</tds:Namespace><tds:XAddr>{escape(cam.xaddr(path))}</tds:XAddr>"
        f"<tds:Version><tt:Major>{major}</tt:Major><tt:Minor>{minor}</tt:Minor></tds:Version></tds:Service>"
        for ns, path, major, minor in cam.services())
    return f"<tds:GetServicesResponse>{services}</tds:GetServicesResponse>"


def get_capabilities(cam: MockOnvifCamera, body: Any) -> str:
    ptz = (f"<tt:PTZ><tt:XAddr>{escape(cam.xaddr('ptz_service'))}</tt:XAddr></tt:PTZ>" if cam.has_ptz else "")
    return ("<tds:GetCapabilitiesResponse><tds:Capabilities>"
            f"<tt:Device><tt:XAddr>{escape(cam.xaddr('device_service'))}</tt:XAddr></tt:Device>"
            f"<tt:Media><tt:XAddr>{escape(cam.xaddr('media_service'))}</tt:XAddr><tt:StreamingCapabilities>"
            "<tt:RTPMulticast>false</tt:RTPMulticast><tt:RTP_TCP>true</tt:RTP_TCP>"
            "<tt:RTP_RTSP_TCP>true</tt:RTP_RTSP_TCP></tt:StreamingCapabilities></tt:Media>"
            f"{ptz}</tds:Capabilities></tds:GetCapabilitiesResponse>")


def get_device_information(cam: MockOnvifCamera, body: Any) -> str:
    return ("<tds:GetDeviceInformationResponse><tds:Manufacturer>eyevla-edge</tds:Manufacturer>"
            "<tds:Model>mock optical PTZ</tds:Model><tds:FirmwareVersion>1.0</tds:FirmwareVersion>"
            "<tds:SerialNumber>0001</tds:SerialNumber><tds:HardwareId>mock</tds:HardwareId>"
            "</tds:GetDeviceInformationResponse>")


# ---- media service --------------------------------------------------------------------------------
def get_profiles(cam: MockOnvifCamera, body: Any) -> str:
    main = (f'<trt:Profiles token="{PTZ_PROFILE}" fixed="true"><tt:Name>MainStream</tt:Name>'
            f"{_ptz_configuration('tt:PTZConfiguration')}</trt:Profiles>")
    sub = f'<trt:Profiles token="{PLAIN_PROFILE}" fixed="true"><tt:Name>SubStream</tt:Name></trt:Profiles>'
    return f"<trt:GetProfilesResponse>{main if cam.has_ptz else ''}{sub}</trt:GetProfilesResponse>"


def _media_uri(tag: str, uri: str) -> str:
    return (f"<{tag}><trt:MediaUri><tt:Uri>{escape(uri)}</tt:Uri><tt:InvalidAfterConnect>false"
            "</tt:InvalidAfterConnect><tt:InvalidAfterReboot>false</tt:InvalidAfterReboot>"
            f"<tt:Timeout>PT60S</tt:Timeout></trt:MediaUri></{tag}>")


def get_snapshot_uri(cam: MockOnvifCamera, body: Any) -> str:
    _profile_token(body)
    return _media_uri("trt:GetSnapshotUriResponse", cam.xaddr("snapshot.jpg"))


def get_stream_uri(cam: MockOnvifCamera, body: Any) -> str:
    _profile_token(body)
    # the mock's RTSP server; without one, a loopback port nobody listens on (a client is refused at
    # once and falls back to snapshots)
    return _media_uri("trt:GetStreamUriResponse", cam.stream_url)


# ---- PTZ service ----------------------------------------------------------------------------------
def _node() -> str:
    return (f'<tptz:PTZNode token="{NODE}" FixedHomePosition="false"><tt:Name>optical head</tt:Name>'
            f"<tt:SupportedPTZSpaces>{_spaces()}</tt:SupportedPTZSpaces>"
            "<tt:MaximumNumberOfPresets>32</tt:MaximumNumberOfPresets><tt:HomeSupported>false"
            "</tt:HomeSupported></tptz:PTZNode>")


def get_nodes(cam: MockOnvifCamera, body: Any) -> str:
    return f"<tptz:GetNodesResponse>{_node()}</tptz:GetNodesResponse>"


def get_node(cam: MockOnvifCamera, body: Any) -> str:
    if text(body, "NodeToken") != NODE:
        raise SoapFault(f"no PTZ node {text(body, 'NodeToken')!r}", ("ter:InvalidArgVal", "ter:NoEntity"))
    return f"<tptz:GetNodeResponse>{_node()}</tptz:GetNodeResponse>"


def get_configurations(cam: MockOnvifCamera, body: Any) -> str:
    return f"<tptz:GetConfigurationsResponse>{_ptz_configuration('tptz:PTZConfiguration')}" \
           f"</tptz:GetConfigurationsResponse>"


def get_configuration(cam: MockOnvifCamera, body: Any) -> str:
    _configuration_token(body, "PTZConfigurationToken")
    return f"<tptz:GetConfigurationResponse>{_ptz_configuration('tptz:PTZConfiguration')}" \
           f"</tptz:GetConfigurationResponse>"


def _configuration_token(body: Any, name: str) -> None:
    if text(body, name) != CONFIG:
        raise SoapFault(f"no PTZ configuration {text(body, name)!r}", ("ter:InvalidArgVal", "ter:NoConfig"))


def get_configuration_options(cam: MockOnvifCamera, body: Any) -> str:
    _configuration_token(body, "ConfigurationToken")
    return ("<tptz:GetConfigurationOptionsResponse><tptz:PTZConfigurationOptions>"
            f"<tt:Spaces>{_spaces()}</tt:Spaces><tt:PTZTimeout><tt:Min>PT1S</tt:Min><tt:Max>PT60S</tt:Max>"
            "</tt:PTZTimeout></tptz:PTZConfigurationOptions></tptz:GetConfigurationOptionsResponse>")


def get_status(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    x, y, z = cam.ptz.position()
    pan_tilt, zoom = cam.ptz.moving()
    cam.moving_reports += int(pan_tilt or zoom)
    state = {True: "MOVING", False: "IDLE"}
    stamp = cam.utc_now().strftime("%Y-%m-%dT%H:%M:%SZ")
    return ("<tptz:GetStatusResponse><tptz:PTZStatus>"
            f"<tt:Position>{_vector(x, y, z)}</tt:Position><tt:MoveStatus><tt:PanTilt>{state[pan_tilt]}"
            f"</tt:PanTilt><tt:Zoom>{state[zoom]}</tt:Zoom></tt:MoveStatus><tt:UtcTime>{stamp}</tt:UtcTime>"
            "</tptz:PTZStatus></tptz:GetStatusResponse>")


def _inside(value: float | None, lo: float, hi: float, what: str) -> float | None:
    if value is not None and not lo - 1e-9 <= value <= hi + 1e-9:
        raise SoapFault(f"{what} {value:g} is outside [{lo:g}, {hi:g}]",
                        ("ter:InvalidArgVal", "ter:InvalidPosition"))
    return value


def absolute_move(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    pan_tilt, zoom = child(body, "Position/PanTilt"), child(body, "Position/Zoom")
    x = _inside(number(pan_tilt, "x"), -1, 1, "pan")
    y = _inside(number(pan_tilt, "y"), -1, 1, "tilt")
    z = _inside(number(zoom, "x"), 0, 1, "zoom")
    speed = (number(child(body, "Speed/PanTilt"), "x"), number(child(body, "Speed/Zoom"), "x"))
    cam.ptz.absolute(x, y, z, speed)
    return "<tptz:AbsoluteMoveResponse/>"


def relative_move(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    pan_tilt, zoom = child(body, "Translation/PanTilt"), child(body, "Translation/Zoom")
    cam.ptz.relative(number(pan_tilt, "x") or 0.0, number(pan_tilt, "y") or 0.0, number(zoom, "x") or 0.0)
    return "<tptz:RelativeMoveResponse/>"


def continuous_move(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    pan_tilt, zoom = child(body, "Velocity/PanTilt"), child(body, "Velocity/Zoom")
    cam.ptz.continuous(number(pan_tilt, "x") or 0.0, number(pan_tilt, "y") or 0.0, number(zoom, "x") or 0.0,
                       duration_s(text(body, "Timeout")))
    return "<tptz:ContinuousMoveResponse/>"


def stop(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    cam.ptz.stop(text(body, "PanTilt", "true") == "true", text(body, "Zoom", "true") == "true")
    return "<tptz:StopResponse/>"


def get_presets(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    presets = "".join(
        f"<tptz:Preset token={quoteattr(p.token)}><tt:Name>{escape(p.name)}</tt:Name>"
        f"<tt:PTZPosition>{_vector(*p.position)}</tt:PTZPosition></tptz:Preset>" for p in cam.ptz.presets())
    return f"<tptz:GetPresetsResponse>{presets}</tptz:GetPresetsResponse>"


def set_preset(cam: MockOnvifCamera, body: Any) -> str:
    _ptz_profile(body)
    try:
        token = cam.ptz.set_preset(text(body, "PresetName"), text(body, "PresetToken") or None)
    except KeyError:
        raise SoapFault("no such preset", ("ter:InvalidArgVal", "ter:NoToken")) from None
    except OverflowError:
        raise SoapFault("no room for another preset", ("ter:Action", "ter:TooManyPresets"),
                        code="env:Receiver") from None
    return (f"<tptz:SetPresetResponse><tptz:PresetToken>{escape(token)}</tptz:PresetToken>"
            "</tptz:SetPresetResponse>")


def _on_preset(cam: MockOnvifCamera, body: Any, act: Callable[[str], None], response: str) -> str:
    _ptz_profile(body)
    try:
        act(text(body, "PresetToken"))
    except KeyError:
        raise SoapFault("no such preset", ("ter:InvalidArgVal", "ter:NoToken")) from None
    return f"<tptz:{response}/>"


def goto_preset(cam: MockOnvifCamera, body: Any) -> str:
    return _on_preset(cam, body, cam.ptz.goto_preset, "GotoPresetResponse")


def remove_preset(cam: MockOnvifCamera, body: Any) -> str:
    return _on_preset(cam, body, cam.ptz.remove_preset, "RemovePresetResponse")


Answer = Callable[[MockOnvifCamera, Any], str]
DEVICE = "http://www.onvif.org/ver10/device/wsdl"
MEDIA = "http://www.onvif.org/ver10/media/wsdl"
PTZ = "http://www.onvif.org/ver20/ptz/wsdl"
ANSWERS: dict[tuple[str, str], Answer] = {
    (DEVICE, "GetSystemDateAndTime"): get_system_date_and_time,
    (DEVICE, "GetServices"): get_services,
    (DEVICE, "GetCapabilities"): get_capabilities,
    (DEVICE, "GetDeviceInformation"): get_device_information,
    (MEDIA, "GetProfiles"): get_profiles,
    (MEDIA, "GetSnapshotUri"): get_snapshot_uri,
    (MEDIA, "GetStreamUri"): get_stream_uri,
    (PTZ, "GetNodes"): get_nodes,
    (PTZ, "GetNode"): get_node,
    (PTZ, "GetConfigurations"): get_configurations,
    (PTZ, "GetConfiguration"): get_configuration,
    (PTZ, "GetConfigurationOptions"): get_configuration_options,
    (PTZ, "GetStatus"): get_status,
    (PTZ, "AbsoluteMove"): absolute_move,
    (PTZ, "RelativeMove"): relative_move,
    (PTZ, "ContinuousMove"): continuous_move,
    (PTZ, "Stop"): stop,
    (PTZ, "GetPresets"): get_presets,
    (PTZ, "SetPreset"): set_preset,
    (PTZ, "GotoPreset"): goto_preset,
    (PTZ, "RemovePreset"): remove_preset,
}
# ONVIF's PRE_AUTH operations (Core spec, access classes): answered without a token
UNAUTHENTICATED = {(DEVICE, "GetSystemDateAndTime"), (DEVICE, "GetServices"), (DEVICE, "GetCapabilities")}
