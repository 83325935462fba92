"""Two spacecraft at once on one ROS domain, in namespaces /sat1 and /sat2, each recorded.

Each spacecraft is the `flexsat sil` process set (flexsat_ros.tools.sil.node_arguments) started
with ``-r __ns:=/satN`` and ``-r /clock:=clock`` (its own sim clock, /satN/clock, since each plant
keeps its own time). Parameter files keyed '/**/node' apply under any namespace: sat1 flies the
committed config/A2.yaml (ky_hat(0) = 0, not the default), sat2 the file `flexsat sil` writes, with
another gamma. Each bag must hold its own namespaced loop topics only, and each run must equal the
offline loop with its own parameters, which it cannot if a node fell back to defaults or heard the
other spacecraft.
"""
from pathlib import Path

import numpy as np
import pytest

from flexsat_ros import bag, interface, params
from flexsat_ros.bag import run as bag_run
from flexsat_ros.model.loop import simulate
from flexsat_ros.tools import report
from flexsat_ros.tools.sil import RECORDER_READY, node_arguments, params_yaml

REPO = Path(__file__).resolve().parents[1]
DURATION = ['duration:=0.5']


def spacecraft(tmp_path: Path) -> dict[str, tuple[str, dict]]:
    """namespace -> (params file, the values it must fly with)."""
    a2 = str(REPO / 'config' / 'A2.yaml')
    sat2_values = params.resolve(str(REPO / 'config' / 'A1.yaml'), [*DURATION, 'gamma:=0.05'])
    sat2_file = tmp_path / 'sat2_run.yaml'
    sat2_file.write_text(params_yaml(sat2_values))
    return {'sat1': (a2, params.resolve(a2, DURATION)), 'sat2': (str(sat2_file), sat2_values)}


@pytest.mark.ros
@pytest.mark.slow
def test_two_spacecraft_in_namespaces_fly_their_own_parameters(procs, tmp_path):
    craft = spacecraft(tmp_path)
    assert craft['sat1'][1]['ky_hat_initial'] != params.defaults()['ky_hat_initial']
    assert craft['sat1'][1]['gamma'] != craft['sat2'][1]['gamma']
    args = {ns: node_arguments(params_file, bag_dir=str(tmp_path / ns), case=ns)
            for ns, (params_file, _) in craft.items()}
    remap = {ns: ['-r', f'__ns:=/{ns}', '-r', '/clock:=clock'] for ns in craft}
    recorders = [procs.start_node('recorder', [*args[ns].pop('recorder'), *remap[ns]],
                                  name=f'{ns}_recorder') for ns in craft]
    for recorder in recorders:
        assert recorder.wait_for_output(RECORDER_READY, 30), recorder.output()
    plants = {}
    for ns in craft:
        for node, node_args in args[ns].items():
            extra = ['-p', DURATION[0]] if node == 'plant' else []
            proc = procs.start_node(node, [*node_args, *extra, *remap[ns]], name=f'{ns}_{node}')
            if node == 'plant':
                plants[ns] = proc
    for ns, plant in plants.items():
        assert plant.wait(timeout=120) == 0, plant.output()
    for proc in procs:                      # loop nodes first, then the recorders finalize
        if not proc.name.endswith('_recorder'):
            proc.stop()
    for proc in procs:
        assert proc.stop() == 0, f'{proc.name}: {proc.output()[-2000:]}'

    for ns, (_, values) in craft.items():
        info = bag.bag_info(str(tmp_path / ns))
        assert info.complete
        loop = {t for t in info.topics if t not in ('/diagnostics', '/rosout', '/parameter_events')}
        expected = {f'/{ns}/{t.name.lstrip("/")}' for t in (*interface.LOOP_TOPICS, interface.RUN)}
        assert loop == expected, f'{ns} bag topics {sorted(info.topics)}'
        # >= : a resent sample is answered again; the load below compares the 50 distinct samples
        assert info.topics[f'/{ns}/flexsat/torque'].message_count >= 50
        recorded, _ = bag_run.load(str(tmp_path / ns))
        offline = report.from_loop(simulate(values))
        # the nodes make the offline loop's calls on float64 messages: the same numbers, bit for bit
        np.testing.assert_array_equal(recorded.ky_hat, offline.ky_hat, err_msg=ns)
        np.testing.assert_array_equal(recorded.u, offline.u, err_msg=ns)
        np.testing.assert_array_equal(recorded.psi, offline.psi, err_msg=ns)
