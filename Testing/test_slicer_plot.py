"""The session plot (issue 13 C) on a real vtkMRMLScene, and the panel's thesis parameters ± SE.

Slices of known pose (depth, elevation, twist moving; a target 1.5 mm off the first pose, so a
correction is sent each time) are registered one by one, with a slice without the frame in
between: the plot table gets one row per tracked slice, only the last `max_rows`, with the thesis
parameters (within 4 standard errors of the truth) and the correction's size (sigma = 50 gives pose
errors of hundredths, test_slicer_register: 0.2 mm and 0.5 deg as in test_slicer_live).
"""
import numpy as np
import pytest
import slicer

from CHICTracking.Logic.core.correction import compute_correction
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.plot import CHART_NAME, COLUMNS, SERIES, TABLE_NAME
from CHICTracking.Logic.mrml.volume import set_world_matrix, update_volume_from_slice
from CHICTracking.Widget.panel_text import thesis_texts

MM_TOL = 0.2
DEG_TOL = 0.5
SE_FACTOR = 4   # a thesis parameter within 4 of its own standard errors (the registration's, from the noise)
# (depth mm, elevation deg, direction deg, twist deg) of each tracked slice
# (within the 5 mm and 5 deg step limits of the target, so that every correction is sent)
TRUTH = [(-1.5, 12.0, 30.0, 0.0), (-0.5, 12.5, 30.0, 1.0), (0.5, 13.0, 30.0, 2.0), (1.5, 13.5, 30.0, 3.0)]
MAX_ROWS = 3


@pytest.fixture(scope="module")
def session():
    geometry = standard_geometry((160, 160), 0.5, 2.0)
    model = FiducialModel.load("chic")
    rng = np.random.default_rng(61)
    scene = slicer.vtkMRMLScene()
    logic = CHICTrackingLogic(scene)
    logic.sessionPlot.max_rows = MAX_ROWS
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    poses = [pose_from_thesis_parameters(d, e, a, t, (39.75, 39.75), geometry) for d, e, a, t in TRUTH]
    target = poses[0].copy()
    target[:3, 3] += [1.5, 0.0, 0.0]
    target_node = logic.outputTransformNode("TargetToScanner")
    set_world_matrix(target_node, target)
    logic.setCorrectionNodes(targetNode=target_node)
    results = []
    for k, pose in enumerate(poses):
        update_volume_from_slice(volume, simulate_slice(model, pose, geometry, SimulationOptions(sigma=50), rng))
        results.append(logic.register(volume))
        assert results[-1].ok, results[-1].reason
        if k == 1:
            image = simulate_slice(model, pose, geometry, SimulationOptions(sigma=50), rng)
            update_volume_from_slice(volume, type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras))
            assert not logic.register(volume).ok
    yield scene, logic, results, poses, target
    logic.cleanup()
    scene.Clear(1)


def column(table, name):
    array = table.GetColumnByName(name)
    return np.array([array.GetValue(i) for i in range(array.GetNumberOfTuples())])


def test_one_row_per_tracked_slice_the_last_max_rows_against_the_truth(session):
    scene, logic, results, poses, target = session
    assert logic.session.rowCount == len(TRUTH) + 1   # the refusal is in the session, not in the plot
    table = scene.GetFirstNodeByName(TABLE_NAME).GetTable()
    assert logic.sessionPlot.rowCount == table.GetNumberOfRows() == MAX_ROWS
    truth = np.array(TRUTH[-MAX_ROWS:])
    for k, name in enumerate(("depth_mm", "elevation_deg", "direction_deg", "twist_deg")):
        plotted = column(table, name)
        np.testing.assert_array_equal(plotted, [getattr(r.thesis, name) for r in results[-MAX_ROWS:]])
        se = np.array([r.standard_errors[name] for r in results[-MAX_ROWS:]])
        assert np.all(np.abs(plotted - truth[:, k]) < SE_FACTOR * se), (name, plotted, se)
        # beside it, the fused pose's (the frame moves 1 mm a slice: each one starts the fusion again)
        fused = column(table, f"fused_{name}")
        np.testing.assert_array_equal(fused, [getattr(r.output.loop.thesis, name) for r in results[-MAX_ROWS:]])
        assert all(r.output.fused.slices == 1 for r in results[-MAX_ROWS:])
    corrections = [compute_correction(pose, target) for pose in poses[-MAX_ROWS:]]
    np.testing.assert_allclose(column(table, "correction_mm"), [c.distance_mm for c in corrections], atol=MM_TOL)
    np.testing.assert_allclose(column(table, "correction_deg"), [c.angle_deg for c in corrections], atol=DEG_TOL)
    # seconds since the first plotted slice (which has left the table)
    np.testing.assert_allclose(column(table, "time_s"), [r.time_s - results[0].time_s for r in results[-MAX_ROWS:]],
                               atol=1e-9)


def test_chart_holds_one_series_per_quantity_on_the_table(session):
    scene, logic, _, _, _ = session
    chart = scene.GetFirstNodeByName(CHART_NAME)
    assert chart.IsA("vtkMRMLPlotChartNode")
    series = [chart.GetNthPlotSeriesNode(i) for i in range(chart.GetNumberOfPlotSeriesNodes())]
    assert [(s.GetXColumnName(), s.GetYColumnName()) for s in series] == [("time_s", c) for c in COLUMNS[1:]]
    assert [s.GetName() for s in series] == [name for _, name, _ in SERIES]
    assert all(s.GetTableNode() is scene.GetFirstNodeByName(TABLE_NAME) for s in series)
    assert logic.sessionPlot.show() is False   # headless: no Plots module, the nodes alone


def test_new_session_empties_the_plot(session):
    _, logic, _, _, _ = session
    logic.newSession()
    assert logic.sessionPlot.rowCount == 0 and logic.session.rowCount == 0


def test_panel_shows_the_thesis_parameters_with_their_standard_errors(session):
    _, _, results, _, _ = session
    result = results[-1]
    se = result.standard_errors
    texts = thesis_texts(result.thesis, se)
    assert texts.elevation == f"{result.thesis.elevation_deg:.2f} ± {se['elevation_deg']:.2f}"
    assert texts.depth == f"{result.thesis.depth_mm:.2f} ± {se['depth_mm']:.2f}"
    assert texts.centre == (f"({result.thesis.centre_mm[0]:.2f} ± {se['centre_x_mm']:.2f}, "
                            f"{result.thesis.centre_mm[1]:.2f} ± {se['centre_y_mm']:.2f})")
    assert 0 < se["twist_deg"] < DEG_TOL and texts.twist.endswith(f"± {se['twist_deg']:.2f}")
    assert thesis_texts(None).direction == "-"
