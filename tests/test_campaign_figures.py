"""Campaign figures (tools/campaign/figures.py) of a real small campaign whose low-inertia runs diverge: every
run on the failure map by status, the runs the envelopes leave out counted in their title (a diverged run
drawn off their axis said so), a histogram with units and bounds for every requirement metric, the
requirement metrics against the dispersed parameters with the diverged runs in a band of their own, plain
tick labels that do not overlap, as many as the panel's size leaves room for, units from the parameter
table, and `campaign report` writing each figure."""
import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg

from flexsat_ros.params import BY_NAME
from flexsat_ros.tools import cli
from flexsat_ros.tools.campaign import command, engine, figures, summary
from flexsat_ros.tools.campaign import store as storemod

REPO = Path(__file__).resolve().parents[1]
# A1 for 1 s: the runs of lowest J + 2 J1 diverge within 0.2 s, the torque bound fails others, and no run
# settles in 1 s (settling_time inf, which >= 0 passes).
SPEC = {'name': 'figures', 'base': {'params_file': str(REPO / 'config' / 'A1.yaml'), 'overrides': {'duration': 1.0}},
        'runs': 16, 'seed': 11,
        'dispersions': {'hub_inertia': {'dist': 'uniform', 'low': 3177.6, 'high': 4766.4},
                        'appendage_inertia': {'dist': 'uniform', 'low': 400.0, 'high': 600.0},
                        'damping_coefficient': {'dist': 'uniform', 'low': 272.5, 'high': 817.5},
                        'disturbance_enabled': {'dist': 'choice', 'values': [True, False]},
                        'disturbance_seed': {'dist': 'seed'}},
        'requirements': ['max_abs_torque <= 10', 'abs(final_pitch_error_deg) <= 60', 'settling_time >= 0'],
        'retain_points': 50}
STATUSES = ('ok', 'failed requirement', 'diverged', 'error')


@pytest.fixture(scope='module')
def flown(tmp_path_factory):
    """The campaign flown by the real command: (store, spec, dispersed parameters, metric names, rows)."""
    tmp = tmp_path_factory.mktemp('figures')
    (tmp / 'spec.yaml').write_text(yaml.safe_dump(SPEC))
    out = tmp / 'dir'
    assert cli.main(['campaign', 'run', str(tmp / 'spec.yaml'), '--out', str(out), '--workers', '1', '--json',
                     '--no-figures']) == 0
    store = storemod.CampaignDir.open(str(out))
    spec = command.archived_spec(store)
    rows = store.rows()
    assert {r['status'] for r in rows} == {'ok', 'failed requirement', 'diverged'}, [r['status'] for r in rows]
    dispersed = [d.name for d in spec.dispersions if d.dist != 'seed']
    return store, spec, dispersed, engine.metric_names(spec.base_values()), rows


@pytest.fixture
def rows(flown):
    """The campaign's rows and one run that could not be built (status error: no values, no time)."""
    *_, rows = flown
    div = next(r for r in rows if r['status'] == 'diverged')
    error = dict(div, index=len(rows), status='error', diverged_time=float('nan'), reason='ValueError: cannot build')
    return [*rows, error]


def counts(rows) -> dict:
    return {s: sum(r['status'] == s for r in rows) for s in STATUSES}


def drawn(fig):
    """Draw the figure (Agg) and return its renderer."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def tick_labels(axis):
    lo, hi = sorted(axis.get_view_interval())
    return [t.label1 for t in axis.get_major_ticks()
            if t.label1.get_visible() and t.label1.get_text() and lo <= t.get_loc() <= hi]


def test_failure_map_draws_every_run_by_status(flown, rows):
    _, spec, dispersed, _, _ = flown
    fig = figures.failure_map_figure(rows, dispersed, spec.requirements, 'figures')
    ax = fig.axes[0]
    by_status = {line.get_gid(): line for line in ax.get_lines()}
    assert set(by_status) == set(STATUSES)
    assert sum(len(line.get_xdata()) for line in by_status.values()) == len(rows)
    assert {s: len(line.get_xdata()) for s, line in by_status.items()} == counts(rows)
    assert len({(line.get_marker(), line.get_color()) for line in by_status.values()}) == 4
    corr = [c for c in summary.failure_correlation(rows, dispersed) if c.get('correlation') is not None]
    x, y = corr[0]['parameter'], corr[1]['parameter']
    assert ax.get_xlabel().startswith(f'{x} [{BY_NAME[x].unit}]') and ax.get_ylabel().startswith(f'{y} [')
    assert f'r = {corr[0]["correlation"]:+.2f}' in ax.get_xlabel()
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    n = counts(rows)
    assert all(any(t.startswith(f'{s} ({n[s]})') for t in legend) for s in STATUSES), legend
    failed = [r for r in rows if r['status'] == 'failed requirement']
    assert f'max_abs_torque <= 10: {len(failed)}' in ' '.join(legend)      # the only one they fail
    assert f'all {len(rows)} runs' in fig.get_suptitle()


def test_envelopes_title_states_the_runs_left_out(flown, rows):
    store, *_ = flown
    n = counts(rows)
    div = [r for r in rows if r['status'] == 'diverged']
    times = [r['diverged_time'] for r in div]

    def without_diverged(index):       # a campaign that kept no trajectory of a diverged run
        return None if index in {r['index'] for r in div} else store.trajectory(index)

    fig = figures.envelopes_figure(rows, without_diverged, 'figures')
    title = fig.get_suptitle()
    kept = n['ok'] + n['failed requirement']
    assert f'{kept} of {len(rows)} runs drawn' in title
    assert f'not drawn (no trajectory kept): {n["diverged"]} diverged (at t = {min(times):.3g} - ' in title
    assert f'{n["error"]} error' in title
    for ax in fig.axes:
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert f'min-max of {kept} runs' in labels
        rug = [line for line in ax.get_lines() if line.get_marker() == '|']
        assert len(rug) == 1 and sorted(rug[0].get_xdata()) == sorted(times)
    assert fig.axes[0].get_ylabel().endswith('[deg]') and fig.axes[1].get_ylabel().endswith('[m]')

    part = store.trajectory(next(r['index'] for r in rows if r['status'] == 'ok'))
    cut = {k: v[: len(v) // 4] * (1 if k == 't' else 1e3) for k, v in part.items()}      # far off the bands

    def with_cut(index):               # a diverged run whose retained part up to divergence was kept
        return cut if index == div[0]['index'] else without_diverged(index)

    fig = figures.envelopes_figure(rows, with_cut, 'figures')
    assert f'{n["diverged"] - 1} diverged (at' in fig.get_suptitle()
    for ax, key in zip(fig.axes, ('pitch_error_deg', 'tip')):
        lo, hi = ax.get_ylim()
        assert lo > cut[key].min() or hi < cut[key].max()             # the axis spans the bands, not it
        label = f'1 diverged, up to divergence\n    reaching {cut[key].min():.3g} to {cut[key].max():.3g} '
        assert any(t.get_text().startswith(label) and t.get_text().endswith(', off the axis')
                   for t in ax.get_legend().get_texts())
        rug = [line for line in ax.get_lines() if line.get_marker() == '|']
        assert sorted(rug[0].get_xdata()) == sorted(times)             # every divergence time marked


def test_histograms_for_every_requirement_metric_with_units_and_bounds(flown, rows):
    _, spec, _, metrics, _ = flown
    fig = figures.histograms_figure(rows, spec.requirements, 'figures')
    axes = [ax for ax in fig.axes if ax.get_visible()]
    wanted = [q.metric for q in spec.requirements]
    assert [ax.get_xlabel() for ax in axes] == [f'{m} [{summary.unit(m)}]' for m in wanted]
    assert 'settling_time [s]' in [ax.get_xlabel() for ax in axes]
    n_value = counts(rows)['ok'] + counts(rows)['failed requirement']
    for ax, q in zip(axes, spec.requirements):
        assert ax.get_ylabel() == 'runs'
        bounds = sorted(line.get_xdata()[0] for line in ax.get_lines())
        assert bounds == sorted({q.bound, -q.bound} if q.use_abs else {q.bound})
        assert all(lo <= b <= hi for b in bounds for lo, hi in [ax.get_xlim()])
        passed = sum(bool(r[f'pass: {q.text}']) for r in rows)
        assert f'{q.text}: {passed} of {len(rows)} pass' in ax.get_title()
        heights = sum((p.get_data().values - p.get_data().baseline).sum() for p in ax.patches)    # stacked steps
        finite = sum(np.isfinite(r[q.metric]) for r in rows)
        assert heights == finite and finite <= n_value
    assert f'{n_value} at inf, not drawn' in axes[2].get_title()             # no run settles in 1 s
    n = counts(rows)
    assert f'not drawn (no metric values): {n["diverged"]} diverged, {n["error"]} error' in fig.get_suptitle()

    other = figures.metrics_figure(rows, metrics, spec.requirements, 'figures')
    shown = [ax.get_xlabel() for ax in other.axes if ax.get_visible()]
    varying = [m for m in summary.metric_columns(rows, metrics) if m not in wanted]
    assert len(shown) == len(varying) and all(label.endswith(']') for label in shown)


def test_scatter_of_requirement_metrics_with_diverged_runs_in_a_band(flown, rows):
    _, spec, dispersed, _, _ = flown
    fig = figures.scatter_figure(rows, dispersed, spec.requirements, 'figures')
    params = [p for p, _ in summary.failure_axes(rows, dispersed, None)]
    assert set(params) == {'hub_inertia', 'appendage_inertia', 'damping_coefficient'}
    grid = np.array(fig.axes).reshape(1 + len(spec.requirements), len(params))
    n = counts(rows)
    for j, p in enumerate(params):
        assert grid[-1, j].get_xlabel() == f'{p} [{BY_NAME[p].unit}]'
        band = [len(line.get_xdata()) for line in grid[0, j].get_lines()]
        assert band == [n['diverged'], n['error']]
        for ax in grid[1:, j]:
            assert sum(len(line.get_xdata()) for line in ax.get_lines() if line.get_marker() != 'None') \
                == n['ok'] + n['failed requirement']
    assert grid[0, 0].get_ylabel() == 'diverged at\n[s]'
    labels = [ax.get_ylabel() for ax in grid[1:, 0]]
    assert labels[0] == 'max_abs_torque\n[N m]' and labels[2] == 'settling_time\n[s]'
    pitch = np.abs([r['final_pitch_error_deg'] for r in rows if r['status'] in ('ok', 'failed requirement')])
    assert np.ptp(pitch) < 1e-4 * pitch.min()      # too close for plain labels: shown from a round reference
    ref = float(re.fullmatch(r'\|final_pitch_error_deg\| - ([0-9.]+)\n\[deg\]', labels[1]).group(1))
    assert round(ref, 3) == ref and np.all(np.abs(pitch - ref) < 0.01)
    notes = [ax.texts[0].get_text() if ax.texts else '' for ax in grid[1:, 0]]    # bounds in the metric's units
    assert notes == ['', 'bound 60 off scale ↑', f'{n["ok"] + n["failed requirement"]} at inf, not drawn']
    assert grid[1, 0].get_lines()[-1].get_ydata()[0] == 10          # the torque bound, within the spread
    assert 'not shown (not numeric or constant): disturbance_enabled' in fig.get_suptitle()


def test_tick_labels_are_plain_and_apart(flown, rows):
    store, spec, dispersed, metrics, _ = flown
    figs = [figures.failure_map_figure(rows, dispersed, spec.requirements),
            figures.envelopes_figure(rows, store.trajectory),
            figures.histograms_figure(rows, spec.requirements),
            figures.metrics_figure(rows, metrics, spec.requirements),
            figures.scatter_figure(rows, dispersed, spec.requirements)]
    for fig in figs:
        renderer = drawn(fig)
        for ax in fig.axes:
            if not ax.get_visible():
                continue
            for axis in (ax.xaxis, ax.yaxis):
                assert axis.get_offset_text().get_text() == ''
                labels = tick_labels(axis)
                assert all('e' not in t.get_text() for t in labels), [t.get_text() for t in labels]
                boxes = [t.get_window_extent(renderer) for t in labels]
                assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:]), \
                    (fig.get_suptitle(), ax.get_xlabel(), [t.get_text() for t in labels])


def test_tick_counts_fit_the_panel():
    """Tick counts come from the panel's size and the labels' widths, without drawing: long labels on a
    narrow panel are fewer, apart, at least two where two fit; a log axis keeps decades."""
    fig, gs, grid = figures._figure((5.0, 2.4), 1, 2)
    (a, b), (c,) = grid[0], figures._figure((1.3, 2.0))[2][0]
    a.plot([1.2340001e-4, 1.2990001e-4], [-123456.5, 987654.5])
    c.plot([1.2340001e-4, 1.2990001e-4], [0, 1])
    b.plot([0.05, 90], [3, 7])
    b.set_xscale('log')
    figures._arrange(fig, gs, grid, 0.1, 0.1)
    figures._arrange(c.figure, c.get_gridspec(), np.array([[c]]), 0.1, 0.1)
    for ax in (a, b, c):
        renderer = drawn(ax.figure)
        for axis in (ax.xaxis, ax.yaxis):
            labels = tick_labels(axis)
            boxes = [t.get_window_extent(renderer) for t in labels]
            assert not any(p.overlaps(q) for i, p in enumerate(boxes) for q in boxes[i + 1:]), \
                [t.get_text() for t in labels]
            assert 1 <= len(labels) and (ax is c and axis is c.xaxis or len(labels) >= 2)
    assert [t.get_text() for t in tick_labels(b.xaxis)] == ['0.1', '1', '10', '100']
    assert len(tick_labels(c.xaxis)) == 1                   # not room for two 0.000125s


def test_values_too_close_for_plain_labels_are_shown_from_a_stated_reference(flown, rows):
    """ky_hat_final moves by about 1e-9 of its -1e5 start in 1 s: the axis shows ky_hat_final + 100000."""
    _, spec, _, metrics, _ = flown
    fig = figures.metrics_figure(rows, metrics, spec.requirements)
    ax = next(ax for ax in fig.axes if ax.get_xlabel().startswith('ky_hat_final'))
    assert ax.get_xlabel() == f'ky_hat_final + 100000 [{BY_NAME["ky_hat_initial"].unit}]'
    values = [r['ky_hat_final'] + 1e5 for r in rows if np.isfinite(r['ky_hat_final'])]
    lo, hi = ax.get_xlim()
    assert lo <= min(values) and max(values) <= hi and hi - lo < 1.0


def test_every_metric_and_parameter_column_has_a_unit(flown):
    *_, metrics, rows = flown
    assert all(summary.unit(m) for m in metrics), [m for m in metrics if not summary.unit(m)]
    for col in rows[0]:
        if col not in ('index', 'seed', 'status', 'reason') and not col.startswith('pass: '):
            assert summary.unit(col), col
    assert summary.unit('Gamma[1]') == BY_NAME['Gamma'].unit and summary.unit('U_hat_final[2]') == 'N m'


def test_report_writes_every_figure(flown, capsys):
    store, *_ = flown
    assert cli.main(['campaign', 'report', store.path, '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    names = ('failure_map', 'envelopes', 'histograms', 'metrics', 'scatter')
    assert [Path(p).name for p in s['figures']] == [f'{n}.png' for n in names]
    for p in s['figures']:
        assert Path(p).stat().st_size > 20000
