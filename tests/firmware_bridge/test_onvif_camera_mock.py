"""Our own mock ONVIF PTZ camera (firmware_bridge.mock.onvif_camera): what CI drives where ipycam cannot run.

Every request the bridge sends to it and every answer it gives are checked against the official ONVIF
schemas (XSD 1.1, xmlschema); its head is optical (degrees per unit, a non-linear zoom), its moves take
time, it refuses a wrong password the way ONVIF says, and it can go away and come back on its port."""

from __future__ import annotations

import base64
import datetime as dt
import os
import urllib.error
import urllib.request

import pytest
from onvif_mock_fixture import PASSWORD, mock_camera, need_client, url

from firmware_bridge.mock.onvif_ptz import Geometry, OpticalPtz, Speeds
from firmware_bridge.mock.onvif_soap import SoapFault, check_token, digest


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


# ---- the head, on a hand-turned clock --------------------------------------------------------------
def test_a_move_takes_time_and_reports_moving_until_it_arrives():
    clock = Clock()
    head = OpticalPtz(Geometry(), Speeds(pan=2.0, tilt=2.0, zoom=1.0), clock=clock)
    head.absolute(0.5, -0.25, 0.4)
    assert head.moving() == (True, True)
    clock.now += 0.125  # pan needs 0.25 s for 0.5 at 2 units/s; tilt shares its time
    x, y, z = head.position()
    assert (x, y) == pytest.approx((0.25, -0.125)) and z == pytest.approx(0.125)
    clock.now += 0.5
    assert head.position() == pytest.approx((0.5, -0.25, 0.4))
    assert head.moving() == (False, False)


def test_speed_fraction_stop_and_a_continuous_move_that_times_out():
    clock = Clock()
    head = OpticalPtz(clock=clock)
    head.absolute(1.0, None, None, speed=(0.25, None))  # 0.5 units/s
    clock.now += 1.0
    assert head.position()[0] == pytest.approx(0.5)
    head.stop()
    clock.now += 1.0
    assert head.position()[0] == pytest.approx(0.5) and head.moving() == (False, False)
    head.continuous(-0.5, 0.0, 0.0, timeout_s=0.5)  # 1 unit/s for 0.5 s
    assert head.moving()[0]
    clock.now += 2.0
    assert head.position()[0] == pytest.approx(0.0) and not head.moving()[0]


def test_the_geometry_is_optical_and_its_zoom_curve_is_not_linear():
    g = Geometry()
    head = OpticalPtz(g, clock=Clock())
    head.absolute(0.2, -0.4, 0.25)
    head.clock.now += 10
    pan, tilt, mag = head.physical_pose()
    assert (pan, tilt) == pytest.approx((35.0, -18.0))  # 175 and 45 degrees per unit
    assert mag == pytest.approx(1 + 11 * 0.25**1.5)  # 2.375x at a quarter of the zoom range, not 3.75x
    assert g.zoom_for(g.magnification(0.6)) == pytest.approx(0.6)


# ---- WS-UsernameToken ------------------------------------------------------------------------------
def _token(user, password_text, created, nonce=b"0123456789abcdef", kind="#PasswordDigest"):
    import xml.etree.ElementTree as ET

    wsse = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd"
    wsu = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd"
    return ET.fromstring(
        f'<w:UsernameToken xmlns:w="{wsse}" xmlns:u="{wsu}"><w:Username>{user}</w:Username>'
        f'<w:Password Type="x{kind}">{password_text}</w:Password>'
        f"<w:Nonce>{base64.b64encode(nonce).decode()}</w:Nonce><u:Created>{created}</u:Created>"
        f"</w:UsernameToken>")


def test_the_password_digest_is_checked_with_its_nonce_and_timestamp():
    now = dt.datetime(2026, 12, 24, 12, 0, 0, tzinfo=dt.timezone.utc)
    created = "2026-12-24T11:59:58Z"
    good = digest(b"0123456789abcdef", created, "pw")
    check_token(_token("admin", good, created), "admin", "pw", now)  # accepted
    for bad in (_token("admin", digest(b"0123456789abcdef", created, "other"), created),
                _token("root", good, created), None,
                _token("admin", digest(b"0123456789abcdef", "2026-12-24T11:40:00Z", "pw"),
                       "2026-12-24T11:40:00Z")):  # 20 minutes old: refused like a wrong password
        with pytest.raises(SoapFault) as refused:
            check_token(bad, "admin", "pw", now)
        assert refused.value.subcodes == ("ter:NotAuthorized",) and refused.value.http_status == 400


# ---- through the bridge ------------------------------------------------------------------------------
def test_the_bridge_moves_the_optical_head_and_waits_for_the_move():
    need_client()
    from firmware_bridge import open_mount

    with mock_camera() as cam:
        mount = open_mount(url(cam), bridge="onvif", password=PASSWORD)
        mount.move_to(34.0, -9.0, 450.0)  # default units: 170 and 45 degrees per unit, 900 zoom units
        assert cam.ptz.position() == pytest.approx((0.2, -0.2, 0.5), abs=1e-6)
        assert not any(cam.ptz.moving())
        pan, _tilt, mag = cam.ptz.physical_pose()
        assert pan == pytest.approx(35.0, abs=1e-4)  # the head's own 175 degrees per unit
        assert mag == pytest.approx(1 + 11 * 0.5**1.5)
        reports = cam.moving_reports
        mount.move_to(-136.0, None, None)  # 1 unit at 2 units/s: MOVING for 0.5 s, polled meanwhile
        assert cam.moving_reports > reports  # the mount saw MOVING and waited on
        assert cam.ptz.position()[0] == pytest.approx(-0.8, abs=1e-6) and not any(cam.ptz.moving())
        mount.close()


def test_a_wrong_password_is_a_clear_error_and_a_skewed_clock_is_named():
    need_client()
    from firmware_bridge import AuthenticationFailed, open_mount

    with mock_camera() as cam:
        with pytest.raises(AuthenticationFailed) as refused:
            open_mount(url(cam), bridge="onvif", password="wrong")
        assert "refused user admin" in str(refused.value) and "wrong" not in str(refused.value)
        assert cam.refused >= 1
    skewed = r"clock is \+(89\d|90\d) s off"  # the right password, the camera 15 minutes ahead
    with mock_camera(clock_offset_s=900.0) as cam, pytest.raises(AuthenticationFailed, match=skewed):
        open_mount(url(cam), bridge="onvif", password=PASSWORD)


def test_faults_for_a_profile_without_ptz_a_fixed_camera_and_a_target_outside_the_space():
    need_client()
    from firmware_bridge import FirmwareError, MountConfigError, open_mount

    with mock_camera() as cam:
        with pytest.raises(MountConfigError, match="profile 'sub' has no PTZ configuration"):
            open_mount(url(cam) + "?profile=sub", bridge="onvif", password=PASSWORD)
        mount = open_mount(url(cam), bridge="onvif", password=PASSWORD)
        with pytest.raises(FirmwareError, match=r"AbsoluteMove refused by the camera: pan 1\.5 is outside"):
            mount.link.absolute_move(1.5, 0.0, None)
        mount.close()
    with mock_camera(has_ptz=False) as cam, pytest.raises(MountConfigError, match="PTZ"):
        open_mount(url(cam), bridge="onvif", password=PASSWORD)


def test_snapshots_need_the_password_and_show_the_pose():
    need_client()
    import cv2
    import numpy as np

    with mock_camera() as cam:
        shot = f"http://127.0.0.1:{cam.port}/onvif/snapshot.jpg"
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(shot, timeout=5)
        assert refused.value.code == 401
        from edge.camera.snapshot import SnapshotCamera

        camera = SnapshotCamera(shot, "admin", PASSWORD)
        before = camera.read_latest().image
        cam.ptz.absolute(0.05, None, None)
        cam.ptz.clock = lambda: 1e12  # the move is over
        after = camera.read_latest().image
        assert before.shape == (240, 320, 3)

        def off(pan_deg):  # mean grey difference from the virtual camera's own view at pan_deg
            view = cam.picture.camera.render((pan_deg, 0.0, 0.0))  # type: ignore[attr-defined]
            return np.abs(after.astype(int) - view.astype(int)).mean()

        # the head's 175 degrees per unit, not the bridge's uncalibrated 170: 8.75 deg, not 8.5
        assert off(0.05 * 175.0) < 0.8 * off(0.05 * 170.0) and off(0.05 * 175.0) < 0.5 * off(0.0)
        assert cv2.imdecode(np.frombuffer(cam.snapshot(
            "Basic " + base64.b64encode(f"admin:{PASSWORD}".encode()).decode())[1], np.uint8), 1) is not None


def test_stopped_it_refuses_connections_and_started_again_it_answers_on_the_same_port():
    need_client()
    from firmware_bridge import ConnectionLost, open_mount

    with mock_camera() as cam:
        mount = open_mount(url(cam), bridge="onvif", password=PASSWORD)
        mount.move_to(17.0, None, None)
        port = cam.port
        cam.stop()
        with pytest.raises(ConnectionLost):  # the client's keep-alive connection was cut too
            mount.position()
        cam.start()
        assert cam.port == port
        again = open_mount(url(cam), bridge="onvif", password=PASSWORD)
        assert again.position().pan_deg == pytest.approx(17.0, abs=1e-3)  # the head kept its pose
        again.close()
        mount.close()


def test_presets_and_a_continuous_move_on_the_head(tmp_path):
    need_client()
    from firmware_bridge import open_mount
    from firmware_bridge.presets import goto_preset, save_preset

    with mock_camera() as cam:
        mount = open_mount(url(cam), bridge="onvif", password=PASSWORD, state_dir=tmp_path)
        mount.move_to(-51.0, 9.0, 180.0)
        save_preset(mount, "door")
        mount.move_to(40.0, -20.0, 0.0)
        goto_preset(mount, "door")
        assert cam.ptz.position() == pytest.approx((-0.3, 0.2, 0.2), abs=1e-5)
        mount.continuous(pan=0.5, timeout_s=2.0)  # towards the pan soft limit at half speed
        assert cam.ptz.moving()[0] and cam.ptz.moves[-1][1][0] == pytest.approx(1.0)
        mount.end_continuous()
        x, y, _ = cam.ptz.position()
        assert not any(cam.ptz.moving()) and -0.3 < x <= 1.0 and y == pytest.approx(0.2, abs=1e-5)
        mount.close()


def test_the_mock_command_serves_a_camera_until_it_is_told_to_stop(tmp_path):
    import signal
    import subprocess
    import sys

    (tmp_path / "pw").write_text("pw\n")
    command = [sys.executable, "-m", "edge.cli", "mock", "--bridge", "onvif",
               "--password-file", str(tmp_path / "pw")]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        address = process.stdout.readline().strip()
        assert address.startswith("onvif://admin@127.0.0.1:"), process.stderr.read()
        port = int(address.rsplit(":", 1)[1])
        soap = ('<e:Envelope xmlns:e="http://www.w3.org/2003/05/soap-envelope"><e:Body>'
                '<GetSystemDateAndTime xmlns="http://www.onvif.org/ver10/device/wsdl"/></e:Body></e:Envelope>')
        request = urllib.request.Request(f"http://127.0.0.1:{port}/onvif/device_service", soap.encode(),
                                         {"Content-Type": "application/soap+xml"})
        with urllib.request.urlopen(request, timeout=10) as reply:
            assert b"UTCDateTime" in reply.read()
        request = urllib.request.Request(f"http://127.0.0.1:{port}/onvif/ptz_service", soap.replace(
            "GetSystemDateAndTime", "GetStatus").replace("ver10/device", "ver20/ptz").encode(),
            {"Content-Type": "application/soap+xml"})
        with pytest.raises(urllib.error.HTTPError) as refused:  # no token: the password file is used
            urllib.request.urlopen(request, timeout=10)
        assert refused.value.code == 400 and b"NotAuthorized" in refused.value.read()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=20) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)


# ---- the schemas -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def schema(tmp_path_factory):
    need_client()
    from onvif_schema_fixture import onvif_schema

    return onvif_schema(tmp_path_factory.mktemp("xsd"), ("device", "media", "ptz"))


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A session of the mount with the mock, every request and answer captured (plus the operations
    the mount itself does not call, through its link)."""
    need_client()
    from onvif_schema_fixture import Capture, exercise

    from firmware_bridge.onvif.address import parse_onvif_url
    from firmware_bridge.onvif.link import OnvifLink
    from firmware_bridge.onvif.mount import OnvifMount

    workdir = tmp_path_factory.mktemp("onvif-mock-schema")
    capture = Capture()
    with mock_camera() as cam:
        link = OnvifLink(parse_onvif_url(url(cam)), PASSWORD, plugins=(capture,))
        link.connect()
        os.environ.setdefault("EYEVLA_ONVIF_PASSWORD", PASSWORD)
        mount = OnvifMount(link, state_dir=workdir)
        token = exercise(mount, link)
        link.goto_preset(token)
        ptz, device = link._ptz, link._client.devicemgmt()
        link.call(ptz, "GetNodes")
        link.call(ptz, "GetNode", NodeToken=link.node_token)
        link.call(ptz, "GetConfigurations")
        link.call(ptz, "GetConfiguration", PTZConfigurationToken=link.configuration_token)
        link.call(ptz, "RemovePreset", ProfileToken=link.profile_token, PresetToken=token)
        link.call(device, "GetCapabilities", Category="All")
        link.call(device, "GetDeviceInformation")
        assert link.clock_skew_s() == pytest.approx(0.0, abs=5)  # GetSystemDateAndTime
        mount.close()
    return capture


def test_every_request_and_every_answer_of_the_mock_is_valid_against_the_official_schema(session, schema):
    from onvif_schema_fixture import name

    checked = {"sent": set(), "got": set()}
    for kind in ("sent", "got"):
        for element in getattr(session, kind):
            errors = list(schema.iter_errors(element))
            assert not errors, (kind, name(element), str(errors[0])[:800])
            checked[kind].add(name(element))
    assert {"GetServices", "GetProfiles", "GetConfigurationOptions", "GetStatus", "AbsoluteMove",
            "RelativeMove", "ContinuousMove", "Stop", "SetPreset", "GetPresets", "GotoPreset", "GetNodes",
            "GetNode", "GetConfigurations", "GetConfiguration", "RemovePreset", "GetCapabilities",
            "GetDeviceInformation", "GetSystemDateAndTime", "GetStreamUri",
            "GetSnapshotUri"} <= checked["sent"]
    assert {f"{op}Response" for op in ("GetServices", "GetProfiles", "GetConfigurationOptions", "GetStatus",
                                        "AbsoluteMove", "GetNodes", "GetPresets", "SetPreset",
                                        "GetCapabilities", "GetSystemDateAndTime",
                                        "GetSnapshotUri")} <= checked["got"]


def test_the_validator_refuses_a_bent_answer(schema):
    from onvif_schema_fixture import etree

    bent = etree.fromstring(  # ipycam's kind of answer: a move status the enumeration lacks
        b'<p:GetStatusResponse xmlns:p="http://www.onvif.org/ver20/ptz/wsdl" '
        b'xmlns:tt="http://www.onvif.org/ver10/schema"><p:PTZStatus><tt:MoveStatus><tt:PanTilt>'
        b"{{pan_tilt_status}}</tt:PanTilt></tt:MoveStatus><tt:UtcTime>2026-01-01T00:00:00Z</tt:UtcTime>"
        b"</p:PTZStatus></p:GetStatusResponse>")
    assert not schema.is_valid(bent)
