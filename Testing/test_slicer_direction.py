"""Near zero tilt the direction is undefined, in the Slicer module as on the page: slices of the
frame at 0° elevation registered on a real vtkMRMLScene, each with the registration's standard
errors. Where the elevation is within 2σ of 0 (``direction_defined``) the panel shows the direction
as "—" (not a value swinging through ±180° with an error of tens of degrees) and the module's plot
has no point for it (NaN, a gap); elsewhere, and at 12° of tilt, both show the value."""
import numpy as np
import pytest
import slicer

from CHICTracking.Logic.core.direction_rule import direction_defined
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import ThesisParameters, pose_from_thesis_parameters
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.plot import TABLE_NAME
from CHICTracking.Logic.mrml.volume import update_volume_from_slice
from CHICTracking.Widget.panel_text import UNDEFINED, thesis_texts

GEOMETRY = standard_geometry((160, 160), 0.5, 2.0)
ELEVATIONS = [0.0] * 6 + [12.0]


@pytest.fixture(scope="module")
def registered():
    model = FiducialModel.load("chic")
    rng = np.random.default_rng(8)
    scene = slicer.vtkMRMLScene()
    logic = CHICTrackingLogic(scene)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    results = []
    for elevation in ELEVATIONS:
        pose = pose_from_thesis_parameters(0.0, elevation, 30.0, 10.0, (39.75, 39.75), GEOMETRY)
        update_volume_from_slice(volume, simulate_slice(model, pose, GEOMETRY, SimulationOptions(sigma=50), rng))
        results.append(logic.register(volume))
        assert results[-1].ok, results[-1].reason
    table = scene.GetFirstNodeByName(TABLE_NAME).GetTable()
    column = table.GetColumnByName("direction_deg")
    plotted = [column.GetValue(i) for i in range(column.GetNumberOfTuples())]
    yield results, plotted
    logic.cleanup()
    scene.Clear(1)


def test_panel_and_plot_show_no_direction_where_it_is_undefined(registered):
    results, plotted = registered
    assert len(plotted) == len(results)
    undefined = [not direction_defined(r.thesis.elevation_deg, r.standard_errors) for r in results]
    # at zero tilt the estimated elevation is about its own error: within 2 sigma most of the time
    assert sum(undefined[:6]) >= 3 and not undefined[6], [(r.thesis.elevation_deg, r.standard_errors["elevation_deg"])
                                                          for r in results]
    for result, u, value in zip(results, undefined, plotted, strict=True):
        texts = thesis_texts(result.thesis, result.standard_errors)
        if u:
            assert texts.direction == UNDEFINED == "—" and np.isnan(value), (texts, value)
            # what the dash replaces: an error bar of tens of degrees
            assert result.standard_errors["direction_deg"] > 5 * result.standard_errors["elevation_deg"]
        else:
            assert texts.direction == (f"{result.thesis.direction_deg:.2f} ± "
                                       f"{result.standard_errors['direction_deg']:.2f}")
            assert value == result.thesis.direction_deg
        assert texts.twist.startswith(f"{result.thesis.twist_deg:.2f} ± ")   # the twist stays defined
    assert abs(plotted[6] - 30.0) < 3.0


def test_the_rule_at_its_edges():
    se = {"elevation_deg": 0.25, "direction_deg": 30.0}
    thesis = ThesisParameters(0.0, (1.0, 2.0), 0.49, 170.0, 5.0)
    assert thesis_texts(thesis, se).direction == "—"
    assert thesis_texts(ThesisParameters(0.0, (1.0, 2.0), 0.50, 170.0, 5.0), se).direction == "170.00 ± 30.00"
    assert not direction_defined(179.6, se) and direction_defined(179.4, se)   # the axis reversed: the same
    assert direction_defined(0.1, None) and thesis_texts(thesis).direction == "170.00"   # no error: no verdict
