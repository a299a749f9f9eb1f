"""The controller's step (elementwise arithmetic on each robot's scalars, kinematics.py) against the
closed loop's traces as the controller gave them before it was written so (tests/data/reference_traces.npz,
made by tests/data/reference_traces.py): the paper's whole scenario with the working gains and a
turning drawn partner with a CPU default run's tuned gains, on MuJoCo's C engine, float64."""
import importlib.util
import pathlib

import numpy as np

DATA = pathlib.Path(__file__).parent / "data"
# absolute, every field: the same arithmetic in another order rounds differently, and the closed loop
# carries the difference (6e-12 seen over the paper's 50 s, both items)
TOL = 1e-9


def _reference_module():
    spec = importlib.util.spec_from_file_location("reference_traces", DATA / "reference_traces.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_closed_loop_equals_its_reference_traces(robot):
    ref = _reference_module()
    stored = np.load(ref.OUT)
    traces = ref.run()
    assert len(traces) == 2
    for i, (label, trace) in enumerate(traces.items()):
        assert str(stored[f"label{i}"]) == label
        assert not np.asarray(trace.fallen).any(), label
        for name, value in trace._asdict().items():
            np.testing.assert_allclose(np.asarray(value, float), stored[f"{i}/{name}"].astype(float), rtol=0, atol=TOL,
                                       err_msg=f"{label}: {name}")
