"""The Tracking panel's thesis-parameter lines: each value with its 1-sigma standard error.

Pure text, no Qt, so that it is tested without a GUI. `standard_errors` is the registration's dict
(``core.thesis_parameters.SE_KEYS``: mm and degrees); without it the values stand alone. Where the
elevation is within 2σ of 0 the direction is undefined (``core.direction_rule.direction_defined``)
and reads `UNDEFINED`, without an error.
"""
from dataclasses import dataclass

from CHICTracking.Logic.core.direction_rule import direction_defined

NO_VALUE = "-"
UNDEFINED = "—"


@dataclass(frozen=True)
class ThesisTexts:
    depth: str = NO_VALUE
    centre: str = NO_VALUE
    elevation: str = NO_VALUE
    direction: str = NO_VALUE
    twist: str = NO_VALUE


def _with_error(value, standard_errors, key) -> str:
    error = None if standard_errors is None else standard_errors.get(key)
    return f"{value:.2f}" if error is None else f"{value:.2f} ± {error:.2f}"


def thesis_texts(thesis, standard_errors=None) -> ThesisTexts:
    """The five lines for `thesis` (a ThesisParameters, or None: dashes)."""
    if thesis is None:
        return ThesisTexts()
    se = standard_errors
    return ThesisTexts(
        depth=_with_error(thesis.depth_mm, se, "depth_mm"),
        centre=(f"({_with_error(thesis.centre_mm[0], se, 'centre_x_mm')}, "
                f"{_with_error(thesis.centre_mm[1], se, 'centre_y_mm')})"),
        elevation=_with_error(thesis.elevation_deg, se, "elevation_deg"),
        direction=(_with_error(thesis.direction_deg, se, "direction_deg")
                   if direction_defined(thesis.elevation_deg, se) else UNDEFINED),
        twist=_with_error(thesis.twist_deg, se, "twist_deg"))


# The robot panel's buttons: the command each sends (the procedure's order; the halts apart).
BRP_PROCEDURE_BUTTONS = {"brpStartUpButton": "START_UP", "brpCalibrationButton": "CALIBRATION",
                         "brpPlanningButton": "PLANNING", "brpTargetingButton": "TARGETING",
                         "brpMoveButton": "MOVE_TO_TARGET", "brpRetractButton": "RETRACT_NEEDLE"}
BRP_HALT_BUTTONS = {"brpStopButton": "STOP", "brpEmergencyButton": "EMERGENCY", "brpManualButton": "MANUAL"}
AWAITED_STYLE = "QPushButton { background-color: #f9a825; font-weight: bold; }"


@dataclass(frozen=True)
class RobotPanelTexts:
    """What the BRP part of the panel shows: the phase line, the robot's last reply with the
    statistics, what the procedure waits for, each procedure button's text (what pressing it
    will do) and the button of the phase awaiting approval (None: none)."""
    phase: str = NO_VALUE
    reply: str = ""
    awaiting: str = NO_VALUE
    buttons: tuple = ()          # (button name, text) for BRP_PROCEDURE_BUTTONS
    highlighted: str | None = None


def _where(view) -> str:
    target = view.target_ras
    if target is None:
        return "no target yet"
    to_go = "" if view.remaining_mm is None else f"; robot {view.remaining_mm:.1f} mm from it"
    return f"target R {target[0]:.1f} A {target[1]:.1f} S {target[2]:.1f}{to_go}"


def robot_panel_texts(view) -> RobotPanelTexts:
    """The texts for a BRP link's `view` (``igtl.robot_reports.RobotView``; None: not BRP)."""
    if view is None:
        return RobotPanelTexts(buttons=tuple((name, command) for name, command in BRP_PROCEDURE_BUTTONS.items()))
    what = {"START_UP": "initialise the robot", "TARGETING": f"travel: {_where(view)}",
            "MOVE_TO_TARGET": f"insert: {_where(view)}"}
    buttons = tuple((name, f"{command}\n{what[command]}" if command in what else command)
                    for name, command in BRP_PROCEDURE_BUTTONS.items())
    awaiting = "nothing: the procedure runs" if not view.waiting else view.waiting
    if view.awaiting is not None:
        awaiting = f"AWAITING YOUR APPROVAL: {view.awaiting} ({what.get(view.awaiting, view.awaiting)})"
    highlighted = next((name for name, command in BRP_PROCEDURE_BUTTONS.items() if command == view.awaiting), None)
    fault = f"; last fault: {view.faults[-1]}" if view.faults else ""
    return RobotPanelTexts(phase=f"{view.phase} (pace {view.pace}){fault}",
                           reply=f"{view.last_reply}\n{view.statistics}", awaiting=awaiting, buttons=buttons,
                           highlighted=highlighted)


def gates_text(config) -> str:
    """The Advanced section's line of the pipeline's gates (a `tracking.pipeline.PipelineConfig`):
    the pose's fit, the step a correction may make, the image's age and the precision at the target."""
    return (f"RMS ≤ {config.max_rms_residual_mm:g} mm, ≥ {config.min_spots} spots; "
            f"step ≤ {config.max_translation_mm:g} mm / {config.max_rotation_deg:g}°; "
            f"image age ≤ {config.max_image_age_s:g} s; "
            f"predicted error at the target ≤ {config.max_target_error_mm:g} mm (1σ)")


def _offset_line(label: str, stats) -> str:
    line = f"{label}: RMS {stats.rms_mm:.2f} mm {stats.rms_deg:.2f}°, worst {stats.worst_mm:.2f} mm"
    if stats.target_count:
        line += f", at the target RMS {stats.rms_target_mm:.2f} mm"
    return line


def accuracy_text(summary) -> str:
    """The Verify section's figures of a ``tracking.robot_accuracy.AccuracySummary``: the moves, then
    one line each for tracked and reported against requested (RMS, worst; mm, degrees, at the target)."""
    if not summary.count:
        return "no move carried out yet"
    lines = [f"{summary.count} move{'s' if summary.count != 1 else ''}",
             _offset_line("tracked vs requested", summary.tracked)]
    if summary.reported is not None:
        lines.append(_offset_line("robot's report vs requested", summary.reported))
    return "\n".join(lines)
