"""The planned pose (core.trajectory) and the tool description (core.tool_model).

Geometry: a known pose gives its target (the pose's image of the tool's tip) and an entry along
its tool axis; planned with that pose as the reference the pose comes back (1e-9), and with any
other reference the plan puts the tip on the target, the axis on the line, and turns the
reference by a rotation with no component about the tool axis (the roll rule). Seeded random
cases, every tool (tip off the origin, any axis). The antiparallel case takes its documented
half-turn; too short a line is a PlanError.
Tool: the built-in loads with the documented default (tip at F's origin, axis +z); a malformed
file is a ToolError (the CHICTrackingError base) whose message names the defect.
"""
import json

import numpy as np
import pytest
from support import rigid_about

from CHICTracking.Logic.core.errors import CHICTrackingError, PlanError, ToolError
from CHICTracking.Logic.core.tool_model import DEFAULT_TOOL, NeedleTool, builtin_tools
from CHICTracking.Logic.core.trajectory import MIN_TRAJECTORY_MM, minimal_rotation, plan_pose, trajectory
from CHICTracking.Logic.core.transforms import exp_so3, log_so3, rigid

SEED = 20240624
CASES = 200


def _random_pose(rng) -> np.ndarray:
    return rigid(exp_so3(rng.normal(size=3) * 1.5), rng.uniform(-200, 200, 3))


def _random_tool(rng) -> NeedleTool:
    axis = rng.normal(size=3)
    return NeedleTool("random", tuple(rng.uniform(-60, 60, 3)), tuple(axis / np.linalg.norm(axis)))


def _points_of(pose, tool, length_mm):
    """What a pose realises: the tip's RAS position (target) and a point `length_mm` back along the
    tool's axis (entry)."""
    target = pose[:3, :3] @ np.asarray(tool.tip_mm) + pose[:3, 3]
    return target, target - length_mm * (pose[:3, :3] @ np.asarray(tool.axis))


def _angle(u, v) -> float:
    return float(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v)))


def test_known_pose_to_points_and_back_recovers_the_pose():
    rng = np.random.default_rng(SEED)
    for _ in range(CASES):
        pose, tool = _random_pose(rng), _random_tool(rng)
        target, entry = _points_of(pose, tool, rng.uniform(MIN_TRAJECTORY_MM, 250))
        planned = plan_pose(trajectory(target, entry), tool, pose)
        np.testing.assert_allclose(planned.target_to_scanner, pose, atol=1e-9)
        assert planned.swing_deg < 1e-6


def test_any_reference_puts_the_tip_on_the_target_and_the_axis_on_the_line_keeping_its_roll():
    rng = np.random.default_rng(SEED + 1)
    for _ in range(CASES):
        tool, reference = _random_tool(rng), _random_pose(rng)
        target, entry = rng.uniform(-150, 150, 3), rng.uniform(-150, 150, 3)
        planned = plan_pose(trajectory(target, entry), tool, reference)
        t = planned.target_to_scanner
        assert np.linalg.norm(t[:3, :3] @ np.asarray(tool.tip_mm) + t[:3, 3] - target) < 0.01
        assert _angle(t[:3, :3] @ np.asarray(tool.axis), target - entry) < 1e-6
        np.testing.assert_allclose(t[:3, :3].T @ t[:3, :3], np.eye(3), atol=1e-12)
        # the turn from the reference, seen in F, has no component about the tool's axis
        turn = log_so3(reference[:3, :3].T @ t[:3, :3])
        assert abs(np.dot(turn, tool.axis)) < 1e-9
        start = reference[:3, :3] @ np.asarray(tool.axis)
        assert planned.swing_deg == pytest.approx(np.degrees(_angle(start, target - entry)), abs=1e-9)


def test_a_reference_rolled_about_the_planned_line_keeps_its_roll_exactly():
    rng = np.random.default_rng(SEED + 2)
    for _ in range(50):
        pose, tool = _random_pose(rng), _random_tool(rng)
        target, entry = _points_of(pose, tool, 80.0)
        # the same line, the frame rolled about the tool's axis through its tip
        roll = rigid(exp_so3(np.asarray(tool.axis) * rng.uniform(-np.pi, np.pi)), np.zeros(3))
        tip = rigid(np.eye(3), tool.tip_mm)
        rolled = pose @ tip @ roll @ np.linalg.inv(tip)
        np.testing.assert_allclose(plan_pose(trajectory(target, entry), tool, rolled).target_to_scanner, rolled,
                                   atol=1e-9)


def test_an_opposite_reference_turns_half_about_the_documented_perpendicular():
    tool = NeedleTool.load()
    reference = rigid_about([0, 0, 1], 30, [5.0, 0.0, 0.0])     # tool axis +z in RAS
    planned = plan_pose(trajectory([0, 0, 0], [0, 0, 50]), tool, reference)   # the line runs along -z
    assert planned.swing_deg == pytest.approx(180.0)
    # 180° about the reference's image of F's x: F's x stays, y and z flip
    r = planned.target_to_scanner[:3, :3]
    np.testing.assert_allclose(r, reference[:3, :3] @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    # an axis within 30° of F's x turns about the perpendicular nearest F's y instead
    along_x = NeedleTool("x", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    planned = plan_pose(trajectory([0, 0, 0], [50, 0, 0]), along_x, np.eye(4))
    np.testing.assert_allclose(planned.target_to_scanner[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-12)


def test_minimal_rotation_of_parallel_vectors_is_no_turn():
    rotation, angle = minimal_rotation([0, 0, 1], [0, 0, 1], [1, 0, 0])
    assert angle == 0.0 and np.array_equal(rotation, np.eye(3))


def test_without_a_reference_the_scanner_axes_stand_in():
    tool = NeedleTool.load()
    planned = plan_pose(trajectory([1, 2, 3], [1, 2, -47]), tool)   # +z in RAS: no turn from identity
    np.testing.assert_allclose(planned.target_to_scanner, rigid(np.eye(3), [1, 2, 3]), atol=1e-12)
    assert planned.trajectory.length_mm == pytest.approx(50.0)


@pytest.mark.parametrize("target, entry, says", [
    ([0, 0, 0], [0, 0, 0.5], "0.50 mm apart"),
    ([0, 0, np.nan], [0, 0, 10], "not a finite"),
])
def test_a_line_without_a_direction_is_a_plan_error(target, entry, says):
    with pytest.raises(PlanError, match=says) as caught:
        trajectory(target, entry)
    assert isinstance(caught.value, CHICTrackingError)


# ------------------------------------------------------------------------------ the tool file
def test_the_built_in_tool_is_the_chic_bore_default():
    tool = NeedleTool.load(DEFAULT_TOOL)
    assert DEFAULT_TOOL in builtin_tools()
    assert (tool.name, tool.tip_mm, tool.axis) == ("chic_bore", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert "bore" in tool.description
    assert NeedleTool.from_dict(tool.as_dict()) == tool


def test_a_tool_file_loads_and_its_axis_is_normalised(tmp_path):
    path = tmp_path / "guide.json"
    path.write_text(json.dumps({"name": "guide", "tip_mm": [0, 0, -40.5], "axis": [0, 0, -2]}))
    tool = NeedleTool.load(path)
    assert (tool.name, tool.tip_mm, tool.axis, tool.description) == ("guide", (0.0, 0.0, -40.5),
                                                                      (0.0, 0.0, -1.0), "")


@pytest.mark.parametrize("content, says", [
    ("{not json", "cannot read tool"),
    (b"\xff\xfe{}", "cannot read tool"),
    ("[1, 2]", "a tool is a JSON object"),
    ('{"name": "g", "tip_mm": [0, 0, 0]}', "field 'axis' is missing"),
    ('{"name": "g", "tip": [0, 0, 0], "tip_mm": [0, 0, 0], "axis": [0, 0, 1]}', "unknown field 'tip'"),
    ('{"name": "", "tip_mm": [0, 0, 0], "axis": [0, 0, 1]}', "not a non-empty string"),
    ('{"name": "g", "tip_mm": [0, 0], "axis": [0, 0, 1]}', "tip_mm is .* not 3 numbers"),
    ('{"name": "g", "tip_mm": [0, true, 0], "axis": [0, 0, 1]}', "not 3 numbers"),
    ('{"name": "g", "tip_mm": [0, 0, 1e999], "axis": [0, 0, 1]}', "not finite"),
    ('{"name": "g", "tip_mm": [0, 0, 5000], "axis": [0, 0, 1]}', "beyond 1000 mm"),
    ('{"name": "g", "tip_mm": [0, 0, 0], "axis": [0, 0, 0]}', "no direction"),
    ('{"name": "g", "description": 3, "tip_mm": [0, 0, 0], "axis": [0, 0, 1]}', "description is"),
])
def test_a_malformed_tool_file_is_a_tool_error_naming_the_defect(tmp_path, content, says):
    path = tmp_path / "tool.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(ToolError, match=says) as caught:
        NeedleTool.load(path)
    assert isinstance(caught.value, CHICTrackingError) and "\n" not in str(caught.value)


def test_a_missing_or_oversized_tool_file_is_a_tool_error(tmp_path):
    with pytest.raises(ToolError, match="no built-in tool 'nowhere'.*built-ins: chic_bore"):
        NeedleTool.load("nowhere")
    big = tmp_path / "big.json"
    big.write_text(" " * (70 << 10) + "{}")
    with pytest.raises(ToolError, match="at most 65536 bytes"):
        NeedleTool.load(big)
    with pytest.raises(ToolError, match="not a tool file"):
        NeedleTool.load(tmp_path)
