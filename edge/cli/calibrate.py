"""`eyevla-edge calibrate`: factory calibration of one unit (mount travel, lens, backlash) into its
calibration file, with the summary table and the `--plot` figure (`edge.calibration.plot`, matplotlib;
a basic OpenCV drawing when matplotlib is not installed). `calibrate target` writes a ChArUco board to
print; `--target board.json` measures with it. `--probe-switches` (opt-in) measures the pan/tilt
travel at the limit switches. The stages live in `edge.calibration.run`, the file format in
`edge.calibration.file`. Heavy modules (numpy, OpenCV) are imported inside the functions so
`eyevla-edge --help` stays fast."""

from __future__ import annotations

import socket
from pathlib import Path

import click


def _parse_steps(value: str) -> list[str]:
    from edge.calibration.stage import STAGES

    steps = [s.strip() for s in value.split(",") if s.strip()]
    bad = [s for s in steps if s not in STAGES]
    if bad or not steps:
        raise click.BadParameter(f"unknown stage(s) {bad or [value]}: use a comma list of {','.join(STAGES)}")
    return steps


@click.group("calibrate", invoke_without_command=True)
@click.option("--port", help="Mount port: /dev/ttyUSB0, a pty path, sim:// (mock firmware), or "
              "onvif://USER@HOST[:PORT] (an ONVIF PTZ camera). Required.")
@click.option(
    "--camera",
    "camera_spec",
    help="Camera on the mount: device index/path, URL, sim:... (virtual PTZ camera), or onvif / "
    "onvif:snapshot (the ONVIF camera's own picture: its stream, else snapshots). Required.",
)
@click.option(
    "--target",
    "target_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Measure with a printed ChArUco board (its .json from `calibrate target`) instead of the scene.",
)
@click.option(
    "--bridge",
    type=click.Choice(["grbl", "modbus", "onvif"]),
    default="grbl",
    show_default=True,
    help="Firmware bridge. onvif: also measures the camera's degrees per pan/tilt unit and writes them "
    "as the file's `units`.",
)
@click.option(
    "--password-file",
    type=click.Path(dir_okay=False),
    default=None,
    help="ONVIF: the camera's password (first line); default $EYEVLA_ONVIF_PASSWORD.",
)
@click.option(
    "--id",
    "unit_id",
    default=None,
    help="Unit id stored in the file (default: the old file's, else unit-<hostname>).",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False),
    default=None,
    help="Calibration file (default: $STATE_DIRECTORY/calibration.json, else the user data dir).",
)
@click.option(
    "--steps",
    default="mount,fov,zoom,backlash,check",
    show_default=True,
    help="Stages to run; the others keep their values from the existing file.",
)
@click.option("--zoom-max", type=float, default=None, help="Highest zoom position to measure (zoom units).")
@click.option(
    "--margin",
    type=float,
    default=1.0,
    show_default=True,
    help="Soft limits sit this far inside the pan/tilt travel (degrees).",
)
@click.option(
    "--settle",
    type=float,
    default=0.0,
    show_default=True,
    help="The least time to wait after a move, seconds. After each move frames are taken until the "
    "picture settles (two consecutive frames within the noise floor, up to 2 s) whatever this is; raise "
    "it for a camera whose picture lags the mount by more than that.",
)
@click.option(
    "--plot",
    type=click.Path(dir_okay=False),
    default=None,
    help="Also draw the zoom curve and the residuals into this PNG.",
)
@click.option(
    "--probe-switches",
    is_flag=True,
    help="Also measure the pan/tilt travel at the limit switches: drive each axis slowly into its far "
    "switch (a hard-limit alarm, then homing again). Default: the travel from the firmware's settings.",
)
@click.option("--yes", "-y", is_flag=True, help="Do not ask before moving the mount (factory line).")
@click.pass_context
def calibrate_command(
    ctx: click.Context,
    port: str | None,
    camera_spec: str | None,
    target_path: str | None,
    bridge: str,
    password_file: str | None,
    unit_id: str | None,
    out: str | None,
    steps: str,
    zoom_max: float | None,
    margin: float,
    settle: float,
    plot: str | None,
    probe_switches: bool,
    yes: bool,
) -> None:
    """Measure the mount and lens of this unit and write its calibration file.

    `eyevla-edge calibrate target --out board.png` prints the ChArUco board for `--target`.
    """
    if ctx.invoked_subcommand is not None:
        return
    for value, hint in ((port, "'--port'"), (camera_spec, "'--camera'")):
        if not value:
            raise click.MissingParameter(ctx=ctx, param_type="option", param_hint=hint)
    from edge.calibration.file import CalibrationFileError, default_calibration_path, load_calibration
    from edge.calibration.stage import Settings

    if bridge == "onvif" and camera_spec.startswith("sim:"):
        # posed by the mount's reported position, it would only measure the unit map it is given
        raise click.BadParameter("with --bridge onvif the picture must be the camera's own: --camera onvif, "
                                 "onvif:snapshot or its stream URL, not a virtual camera",
                                 param_hint="--camera")
    target = _load_target(target_path) if target_path else None

    stages = _parse_steps(steps)
    path = Path(out) if out else default_calibration_path()
    _check_writable(path)  # before the mount moves, not after minutes of measuring
    previous = None
    if path.exists():
        try:
            previous = load_calibration(path)
        except CalibrationFileError as exc:
            if set(stages) != {"mount", "fov", "zoom", "backlash", "check"}:
                raise click.ClickException(
                    f"{exc} (a partial --steps run needs a valid file to start from)"
                ) from None
            click.echo(f"warning: ignoring the unreadable old file ({exc})", err=True)
    if previous is None and "mount" not in stages:
        stages = ["mount", *stages]
    unit = unit_id or (previous.unit_id if previous else f"unit-{socket.gethostname()}")
    if margin < 0:
        raise click.BadParameter(f"--margin {margin} must be >= 0 degrees", param_hint="--margin")
    if zoom_max is not None and zoom_max <= 0:
        raise click.BadParameter(f"--zoom-max {zoom_max} must be > 0 zoom units", param_hint="--zoom-max")
    if settle < 0:
        raise click.BadParameter(f"--settle {settle} must be >= 0 seconds", param_hint="--settle")

    click.echo(
        f"Calibrating unit {unit} on {port} ({bridge}) with camera {camera_spec}: stages {', '.join(stages)}."
    )
    click.echo(
        "This homes every axis, then pans and tilts a few degrees either way, steps the zoom through its "
        "range and re-aims once."
    )
    if probe_switches and "mount" in stages:
        click.echo(
            "With --probe-switches it first drives each pan/tilt axis slowly into its far limit switch "
            "(the firmware raises a hard-limit alarm there), then homes again."
        )
    click.echo(f"The result goes to {path}" + (" (the old file is kept as .bak)." if path.exists() else "."))
    if not yes and not _confirm_move():
        raise click.Abort()

    settings = Settings(
        margin_deg=margin, zoom_max_units=zoom_max, settle_s=settle, probe_switches=probe_switches
    )
    cal = _run(port, camera_spec, bridge, unit, stages, previous, settings, target, password_file)

    from edge.calibration.file import save_calibration

    try:
        written = save_calibration(cal, path)
    except CalibrationFileError as exc:
        raise click.ClickException(str(exc)) from None
    rows = [("quantity", "value", "± (1 sigma)", "residual", "unit"), *summary_rows(cal)]
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    click.echo("")
    for i, row in enumerate(rows):
        click.echo("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        if i == 0:
            click.echo("  ".join("-" * w for w in widths))
    for line in method_lines(cal):
        click.echo(line)
    click.echo(f"\nwrote {written}")
    if plot:
        _write_plot(cal, plot, settings)


def _write_plot(cal, plot: str, settings) -> None:
    """The matplotlib figure (edge.calibration.plot); without matplotlib, the basic OpenCV one."""
    from edge.calibration.plot import plot_available, save_plot

    if plot_available():
        try:
            save_plot(cal, plot, settings)
        except (OSError, ValueError) as exc:
            raise click.ClickException(
                f"could not write the plot {plot} ({exc}): pass a writable path"
            ) from None
    else:
        import cv2

        if not cv2.imwrite(str(plot), render_plot(cal)):
            raise click.ClickException(f"could not write the plot {plot}: pass a writable .png path")
        click.echo("note: matplotlib is not installed, so this is the basic plot: "
                   "pip install 'eyevla-edge[plot]' for the full figure")
    click.echo(f"plot: {plot}")


def _check_writable(path: Path) -> None:
    import os

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise click.ClickException(
            f"cannot create the directory for {path} ({exc.strerror}): pass a writable --out"
        ) from None
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise click.ClickException(f"cannot write {path} (permission denied): pass a writable --out")


def _load_target(path: str):
    from edge.calibration.target import TargetError, load_target

    try:
        return load_target(path)
    except TargetError as exc:
        raise click.BadParameter(str(exc), param_hint="--target") from None


@calibrate_command.command("target")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="The board image (.png).")
@click.option("--squares", default="11x8", show_default=True, help="Squares across x down.")
@click.option("--dpi", type=int, default=300, show_default=True, help="Printer resolution.")
@click.option("--square-mm", type=float, default=None, help="Square side (default: the largest fitting A4).")
def target_command(out: str, squares: str, dpi: int, square_mm: float | None) -> None:
    """Write a ChArUco board to print (PNG) and its description (.json) for `calibrate --target`."""
    from edge.calibration.target import TargetError, make_target, parse_squares, write_target

    try:
        target = make_target(parse_squares(squares), dpi=dpi, square_mm=square_mm)
        png, side = write_target(out, target)
    except TargetError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {png} and {side}")
    click.echo(
        f"print it at 100% scale (no fit-to-page) at {dpi} dpi: "
        f"{target.width_mm:g} x {target.height_mm:g} mm, "
        f"{target.squares_x} x {target.squares_y} squares of {target.square_mm:g} mm "
        f"({target.dictionary} markers of {target.marker_mm:g} mm)"
    )
    click.echo(
        "mount it flat and facing the camera, filling about half the widest view; then run "
        f"`eyevla-edge calibrate --target {side} --port ... --camera ...`"
    )


def _run(port, camera_spec, bridge, unit, stages, previous, settings, target=None, password_file=None):
    """Open the mount and camera, run the stages, and always stop and close both."""
    from edge.calibration.run import calibrate
    from edge.calibration.stage import CalibrationError
    from firmware_bridge import MountError, open_mount

    opts = {"password_file": password_file} if bridge == "onvif" else {}
    try:
        mount = open_mount(port, bridge=bridge, **opts)
    except (MountError, OSError) as exc:
        raise click.ClickException(f"cannot open the mount on {port}: {exc}") from None
    camera = None
    try:
        camera = _open_camera(camera_spec, mount, password_file)
        return calibrate(
            mount,
            # a frame taken after the move (and the settle time), not one still buffered from before it
            lambda: camera.read_fresh().image,
            unit_id=unit,
            bridge=bridge,
            stages=stages,
            previous=previous,
            settings=settings,
            progress=lambda msg: click.echo(msg, err=False),
            target=target,
        )
    except KeyboardInterrupt:
        _stop(mount)
        raise click.ClickException(
            "calibration interrupted: nothing was written, the previous file is unchanged"
        ) from None
    except (CalibrationError, MountError, ValueError, RuntimeError) as exc:
        _stop(mount)
        raise click.ClickException(f"calibration failed, nothing was written: {exc}") from None
    finally:
        if camera is not None:
            camera.close()
        mount.close()


def _open_camera(spec: str, mount, password_file: str | None = None):
    """The camera; a virtual camera renders the pose the mount actually has.

    With the in-process mock firmware (`sim://`) that is the simulator's physical pose (backlash
    included); with real firmware, the position the firmware reports. `onvif` / `onvif:snapshot`: the
    ONVIF camera's own picture (never a virtual camera posed by the mount's position: that would
    measure the unit map it is given, not the camera's).
    """
    from edge.camera.open import open_camera

    if spec in ("onvif", "onvif:snapshot"):
        from edge.camera.onvif import open_onvif_camera
        from edge.frames import CameraError
        from firmware_bridge import MountError
        from firmware_bridge.onvif.address import read_password

        link = getattr(mount, "link", None)
        if link is None:
            raise click.ClickException(f"--camera {spec} needs --bridge onvif (the picture comes from the "
                                       f"camera)")
        try:
            return open_onvif_camera(link, read_password(password_file), prefer_stream=spec == "onvif")
        except (CameraError, MountError) as exc:
            raise click.ClickException(f"cannot open the camera {spec!r}: {exc}") from None
    pose_source = None
    if spec.startswith("sim:"):
        sim = getattr(mount, "simulator", None)
        physical = getattr(sim, "physical_pose", None) if sim is not None else None
        pose_source = physical if callable(physical) else (lambda: mount.position().as_tuple())
    try:
        return open_camera(spec, pose_source=pose_source)
    except (ValueError, RuntimeError, OSError) as exc:
        raise click.ClickException(f"cannot open the camera {spec!r}: {exc}") from None


def _stop(mount) -> None:
    """Stop motion after a failure; the link may already be gone (close() follows anyway)."""
    from firmware_bridge import MountError

    try:
        mount.stop()
    except (MountError, OSError) as exc:
        click.echo(f"warning: could not stop the mount cleanly ({exc})", err=True)


# ---------------------------------------------------------------------------------- reporting
def summary_rows(cal) -> list[tuple[str, str, str, str, str]]:
    """(quantity, value, uncertainty, residual, unit) rows for the summary table."""

    def fmt(x: float, digits: int) -> str:
        return f"{(0.0 if abs(x) < 1e-6 else x):.{digits}g}"  # fit noise of 1e-10 reads as 0

    rows = [
        (name, fmt(m.value, 4), "" if m.uncertainty is None else fmt(m.uncertainty, 2), fmt(m.residual, 3),
         m.unit)
        for name, m in cal.measurements.items()
    ]
    for axis, lim in cal.soft_limits.items():
        unit = "units" if axis == "zoom" else "deg"
        rows.append((f"soft_limits.{axis}", f"[{lim['min']:g}, {lim['max']:g}]", "", "", unit))
    if "centring_error_px" in cal.check:
        rows.append(
            (
                "check.centring_error_px",
                f"{cal.check['centring_error_px']:.2f}",
                "",
                "",
                f"px (limit {cal.check.get('limit_px', 0):.1f})",
            )
        )
    return rows


def method_lines(cal) -> list[str]:
    """How the zoom curve was measured: the steps, up to which zoom, and how it was extended."""
    zoom = cal.methods.get("zoom")
    if not zoom:
        return []
    steps = ", ".join(f"{x:.3g}" for x in zoom.get("steps_units", []))
    lines = [
        f"\nzoom curve: measured up to {zoom.get('measured_to_units', 0):g} units in steps of [{steps}] "
        f"units ({zoom.get('halvings', 0)} halved on weak matches)"
    ]
    measured, extended = zoom.get("measured_to_units", 0), zoom.get("extended_to_units", 0)
    if extended > measured + 1e-6:
        lines.append(f"  extended to {extended:g} units by a {zoom.get('extension')}")
        if extended > 2 * measured:
            lines.append(
                f"  warning: more than half of the zoom range is extrapolated (beyond {measured:g} units): "
                f"for the long end, point the camera at finer detail or use a printed target (--target)"
            )
    return lines


def render_plot(cal, width: int = 1000, height: int = 420):
    """A BGR image: the zoom curve (measured points and fitted table) and the residuals, drawn with OpenCV."""
    import numpy as np

    img = np.full((height, width, 3), 255, np.uint8)
    half = width // 2
    _plot_panel(
        img,
        (0, 0, half, height),
        "zoom curve: magnification vs zoom units",
        [(s["zoom_units"], s["magnification"]) for s in cal.zoom_samples],
        [tuple(r) for r in cal.camera.get("zoom_table", [])],
    )
    resid = [(i, float(s.get("residual_px", 0.0))) for i, s in enumerate(cal.zoom_samples)]
    first = len(resid)  # the sweeps' bars follow the zoom steps' on the same axis
    resid_sweep = [
        (first + i, abs(float(s.get("residual_px", 0.0)))) for i, s in enumerate(cal.sweep_samples)
    ]
    _plot_panel(
        img,
        (half, 0, width - half, height),
        "residuals px by measurement: zoom steps (red), pan/tilt sweeps (blue)",
        resid,
        [],
        bars=True,
        extra=resid_sweep,
    )
    return img


def _plot_panel(img, rect, title, points, line, *, bars=False, extra=()):
    import cv2
    import numpy as np

    x0, y0, w, h = rect
    left, right, top, bottom = x0 + 60, x0 + w - 20, y0 + 40, y0 + h - 40
    cv2.putText(img, title, (x0 + 10, y0 + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (right, bottom), (0, 0, 0), 1)
    allpts = list(points) + list(line) + list(extra)
    if not allpts:
        cv2.putText(img, "no data", (left + 10, top + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1)
        return
    xs = [p[0] for p in allpts]
    ys = [p[1] for p in allpts]
    xmin, xmax = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    ymin, ymax = (
        (0.0, max(ys) * 1.1 or 1.0) if bars else (min(ys), max(ys) if max(ys) > min(ys) else min(ys) + 1)
    )

    def to_px(x, y):
        return (
            int(left + (x - xmin) / (xmax - xmin) * (right - left)),
            int(bottom - (y - ymin) / (ymax - ymin) * (bottom - top)),
        )

    for frac in (0.0, 0.5, 1.0):
        yv = ymin + frac * (ymax - ymin)
        xv = xmin + frac * (xmax - xmin)
        _, py = to_px(xmin, yv)
        px, _ = to_px(xv, ymin)
        cv2.putText(
            img, f"{yv:.3g}", (x0 + 5, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA
        )
        cv2.putText(
            img,
            f"{xv:.3g}",
            (px - 10, bottom + 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.38,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    if line:
        pts = np.array([to_px(x, y) for x, y in line], np.int32)
        cv2.polylines(img, [pts], False, (200, 120, 0), 2, cv2.LINE_AA)
    for x, y in points:
        if bars:
            cv2.line(img, to_px(x, ymin), to_px(x, y), (0, 0, 220), 5)
        else:
            cv2.circle(img, to_px(x, y), 4, (0, 0, 220), -1, cv2.LINE_AA)
    for x, y in extra:
        px, py = to_px(x, y)
        cv2.line(img, (px + 4, to_px(x, ymin)[1]), (px + 4, py), (220, 80, 0), 3)


def _confirm_move() -> bool:
    """Ask before the mount moves. No answer at all (standard input closed: a script, a pipe, ssh without
    a terminal) is an error that says to pass --yes, not click's bare "Aborted!"."""
    import sys

    try:
        return click.confirm("Keep the area around the mount clear. Move the mount now?", default=False)
    except click.Abort:
        if sys.stdin is None or not sys.stdin.isatty():
            click.echo()
            raise click.ClickException("calibrate asks before it moves the mount, and no answer came "
                                       "(standard input is not a terminal): pass --yes to move without "
                                       "asking") from None
        raise
