"""Campaign figures (PNG) from the campaign directory alone. Each figure accounts for every run: what it
cannot draw (a diverged or error run has no metric values, perhaps no trajectory) is drawn apart or counted
in its title.

    failure_map.png  every run over the two dispersed parameters most correlated with failure, by status
    envelopes.png    pitch error and tip deflection over time: bands and median over the runs with a
                     trajectory, the worst runs drawn out, the diverged ones up to their divergence, every
                     divergence time marked
    histograms.png   each requirement metric with its bounds, stacked by status
    metrics.png      every other metric that varies over the runs
    scatter.png      each requirement metric against each numeric dispersed parameter; diverged runs in a
                     band above, at their divergence time

The layout is arithmetic, made before the one drawing that writes the PNG: the margins from the sizes of
the texts around the panels, the tick counts from the axes' lengths and the tick labels' widths.
Each *_figure function returns its matplotlib Figure (None: nothing to draw); write_all saves them.
"""
from __future__ import annotations

import functools
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from matplotlib import rcParams
from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, StepPatch
from matplotlib.ticker import FixedLocator, FuncFormatter, LogLocator, MaxNLocator, NullLocator, ScalarFormatter

from .summary import failure_axes, metric_columns, unit

DPI = 100
WORST = 3                  # runs drawn out in the envelopes
BINS = 30                  # histogram bins over the values' range, each at least 1 % of the axis
# Marker per status, drawn in this order (the rarer ones on top).
STATUS = {'ok': {'color': 'C0', 'marker': 'o', 'ms': 3, 'alpha': 0.6},
          'failed requirement': {'color': 'C1', 'marker': '^', 'ms': 6},
          'diverged': {'color': 'C3', 'marker': 'x', 'ms': 6, 'mew': 1.5},
          'error': {'color': 'k', 'marker': 's', 'ms': 5}}
NO_VALUE = ('diverged', 'error')        # their rows have no metric values
HAS_VALUE = ('ok', 'failed requirement')
BOUND = {'color': 'k', 'ls': '--', 'lw': 1.2}
STEPS = [1, 2, 2.5, 5, 10]              # tick steps (times a power of ten)
WORST_COLORS = ('C2', 'C4', 'C8')       # not a status color
# Trajectory channel (store.trajectory), the metric that is its peak, what it is.
CHANNELS = (('pitch_error_deg', 'max_abs_pitch_error_deg', 'pitch error psi - v2'),
            ('tip', 'max_abs_tip_deflection', 'tip deflection'))
PAD = 0.1                  # inches: figure edge to text, and between neighbouring panels' texts
TICK_GAP = 0.08            # inches at least between neighbouring tick labels


def _value(row: dict, column: str) -> float:
    v = row.get(column)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _values(rows: list[dict], column: str) -> np.ndarray:
    return np.array([_value(r, column) for r in rows], dtype=float)


def _statuses(rows: list[dict]) -> np.ndarray:
    return np.array([r['status'] for r in rows])


def _counts(rows: list[dict]) -> dict[str, int]:
    return {s: sum(r['status'] == s for r in rows) for s in STATUS}


def _status_handles(rows: list[dict], statuses=tuple(STATUS), bars: bool = False) -> list:
    """Legend entries 'status (runs)': markers, or bars for histograms."""
    counts = _counts(rows)
    return [Patch(color=STATUS[s]['color'], label=f'{s} ({counts[s]})') if bars else
            Line2D([], [], ls='none', label=f'{s} ({counts[s]})', **STATUS[s]) for s in statuses]


# --- layout ------------------------------------------------------------------------------------------
def _figure(size: tuple[float, float], nrows: int = 1, ncols: int = 1, height_ratios=None, **share):
    """A figure (Agg canvas) and its grid of panels: (fig, gridspec, 2-d array of axes)."""
    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(nrows, ncols, height_ratios=height_ratios)
    return fig, gs, gs.subplots(squeeze=False, **share)


@functools.lru_cache(maxsize=None)
def _glyph(c: str) -> tuple[float, float]:
    """Advance width and line height (inches) of a tick label's character: the widths of a plain number's
    characters add up to the label's width exactly (no kerning between digits)."""
    prop, renderer = FontProperties(size=rcParams['xtick.labelsize']), RendererAgg(1, 1, DPI)
    width = renderer.get_text_width_height_descent(c, prop, ismath=False)[0]
    height = renderer.get_text_width_height_descent('lp', prop, ismath=False)[1]     # a Text's one line
    return width / DPI, height / DPI


def _ticks(axis, length: float, most: int, integer: bool = False) -> tuple[float, float]:
    """Plain tick labels (no offset, no power of ten) on the axis, as many (at most most + 1 on a linear
    axis) as leave TICK_GAP between neighbours on its length (inches), by arithmetic on the labels'
    widths; fixed there (no ticks made outside the view). The widest label and how far a label reaches
    past the axis' ends (inches)."""
    if axis.get_scale() == 'linear':
        fmt = ScalarFormatter(useOffset=False)
        fmt.set_scientific(False)
        locators = (MaxNLocator(nbins=n, steps=STEPS, integer=integer) for n in range(most, 0, -1))
    else:
        fmt = FuncFormatter(lambda v, _: f'{v:g}')
        axis.set_minor_locator(NullLocator())         # decades only: a minor tick costs as much as a major
        locators = (LogLocator(numticks=n) for n in range(most + 1, 1, -1))
    axis.set_major_formatter(fmt)
    lo, hi = sorted(axis.get_view_interval())
    scale = axis.get_transform().transform
    a, b = scale(np.array([lo, hi]))
    for locator in locators:
        locs = locator.tick_values(lo, hi)
        locs = locs[(lo <= locs) & (locs <= hi)]
        widths = [sum(_glyph(c)[0] for c in label) for label in fmt.format_ticks(locs)]
        pos = (scale(locs) - a) / (b - a) * length
        sizes = [_glyph('0')[1]] * len(locs) if axis.axis_name == 'y' else widths
        if all(pos[i + 1] - pos[i] >= (sizes[i] + sizes[i + 1]) / 2 + TICK_GAP for i in range(len(locs) - 1)):
            break
    else:              # not even two labels fit: one
        locs, pos, widths = locs[:1], pos[:1], widths[:1]
    axis.set_major_locator(FixedLocator(locs))
    past = max([0.0] + [max(w / 2 - p, w / 2 + p - length) for p, w in zip(pos, widths)])
    return max(widths, default=0.0), past


def _size(artist, renderer) -> tuple[float, float]:
    """Width and height (inches) of a text or legend wherever it is placed (0, 0 for an empty text)."""
    box = artist.get_window_extent(renderer)
    return box.width / DPI, box.height / DPI


def _arrange(fig, gs, axes, top: float, bottom: float, right: float = PAD, xbins: int = 5, ybins: int = 6,
             integer_y: bool = False) -> Figure:
    """Place the panels of gs (axes: their array, None where there is none) by arithmetic, without
    drawing: around each its title above, its tick labels and axis labels below and left; top inches
    above them all (suptitle), bottom below (legend), right to the right. The tick counts then fit the
    panels' sizes (_ticks)."""
    renderer = fig.canvas.get_renderer()
    width, height = fig.get_size_inches()
    nr, nc = axes.shape
    shown = [(i, j, ax) for (i, j), ax in np.ndenumerate(axes) if ax is not None]
    space = (rcParams['xtick.major.size'] + rcParams['xtick.major.pad']) / 72     # axis to its tick labels

    def beside(text, pad: float, side: int) -> float:        # a text's extent across its axis, with its pad
        extent = _size(text, renderer)[side]
        return extent + pad / 72 if extent else 0.0

    above, below, left = np.zeros(nr), np.zeros(nr), np.zeros(nc)
    for i, j, ax in shown:
        above[i] = max(above[i], beside(ax.title, rcParams['axes.titlepad'], 1))
        if ax.xaxis.get_tick_params()['labelbottom']:
            below[i] = max(below[i], space + _glyph('0')[1] + beside(ax.xaxis.label, ax.xaxis.labelpad, 1))
    hgap = max(below[:-1] + above[1:], default=0.0) + 2 * PAD     # room for tick marks and markers at an edge
    top, bottom = top + above[0], bottom + below[-1]
    ratios = np.array(gs.get_height_ratios() or [1.0] * nr)
    rows_h = (height - top - bottom - (nr - 1) * hgap) * ratios / ratios.sum()
    for i, j, ax in shown:
        widest, _ = _ticks(ax.yaxis, rows_h[i], ybins, integer_y)
        if ax.yaxis.get_tick_params()['labelleft']:
            left[j] = max(left[j], space + widest + beside(ax.yaxis.label, ax.yaxis.labelpad, 0))
    past = 0.0
    for _ in range(2):          # the x tick labels reaching past their panel's sides need room too
        lm, rm = max(left[0], past) + PAD, right + past
        wgap = max(max(left[1:], default=0.0), 2 * past) + PAD
        panel_w = (width - lm - rm - (nc - 1) * wgap) / nc
        past = max(_ticks(ax.xaxis, panel_w, xbins)[1] for _, _, ax in shown)
    fig.subplots_adjust(left=lm / width, right=1 - rm / width, bottom=bottom / height, top=1 - top / height,
                        wspace=wgap / panel_w, hspace=hgap / rows_h.mean())
    return fig


def _suptitle(fig, text: str) -> float:
    """The figure's title at its top; the inches it takes there."""
    height = fig.get_size_inches()[1]
    box = fig.suptitle(text, y=1 - PAD / height).get_window_extent(fig.canvas.get_renderer())
    return height - box.y0 / DPI + PAD


def _bottom_legend(fig, **kw) -> float:
    """A legend centered at the figure's foot; the inches it takes there."""
    height = fig.get_size_inches()[1]
    box = fig.legend(loc='lower center', bbox_to_anchor=(0.5, PAD / height), **kw).get_window_extent(
        fig.canvas.get_renderer())
    return box.y1 / DPI + PAD


def _reference(x: np.ndarray) -> float:
    """0, or a round number near values too close together for plain tick labels (largest magnitude over
    1e4 spreads): the axis then shows value - reference, the reference in its label."""
    x = x[np.isfinite(x)]
    if not x.size:
        return 0.0
    lo, hi = float(x.min()), float(x.max())
    top = max(abs(lo), abs(hi))
    if hi == lo or top < 1e4 * (hi - lo):
        return 0.0
    q = 10.0 ** math.floor(math.log10(top))
    while max(abs(lo - (ref := round((lo + hi) / 2 / q) * q)), abs(hi - ref)) >= 100 * (hi - lo):
        q /= 10
    return ref


def _label(column: str, ref: float = 0.0, value: str | None = None, sep: str = ' ') -> str:
    """'name [unit]', value replacing the name (e.g. '|name|'), minus the reference if any; sep before
    the unit ('\\n' for a narrow axis)."""
    u = unit(column)
    text = (value or column) + ('' if ref == 0 else f' {"-" if ref > 0 else "+"} {abs(ref):.12g}')
    return text + ('' if u is None else f'{sep}[{u}]')


def _unit_after(column: str) -> str:
    """' unit' after a value ('' for none or dimensionless)."""
    u = unit(column)
    return '' if u in (None, '-') else f' {u}'


def _by_metric(requirements) -> dict[str, list]:
    out: dict[str, list] = {}
    for q in requirements:
        out.setdefault(q.metric, []).append(q)
    return out


def _bounds(qs, signed: bool = True) -> list[float]:
    """The bound values of a metric's requirements; an abs() requirement bounds both signs if signed."""
    return [b for q in qs for b in ((q.bound, -q.bound) if q.use_abs and signed else (q.bound,))]


# --- failure map -------------------------------------------------------------------------------------
def failure_map_figure(rows: list[dict], dispersed: list[str], requirements=(), name: str = '') -> Figure | None:
    """Every run over the two numeric dispersed parameters most correlated with failure (summary's
    failure_correlation), one marker and color per status, counts in the legend (a failed requirement's
    runs by requirement). With one such parameter, the run index is the other axis."""
    axes = failure_axes(rows, dispersed)
    if not axes:
        return None
    if len(axes) == 1:
        axes.append(('index', None))
    (px, rx), (py, ry) = axes
    fig, gs, grid = _figure((10, 7.5))
    ax = grid[0, 0]
    x, y, st = _values(rows, px), _values(rows, py), _statuses(rows)
    for s, style in STATUS.items():
        m = st == s
        ax.plot(x[m], y[m], ls='none', gid=s, **style)
    for setter, col, r in ((ax.set_xlabel, px, rx), (ax.set_ylabel, py, ry)):
        setter('run index' if col == 'index' else
               _label(col) + ('' if r is None else f'\ncorrelation with failure r = {r:+.2f}'))
    ax.grid(True, alpha=0.3)
    handles = _status_handles(rows)
    failed = [r for r in rows if r['status'] == 'failed requirement']
    why = [f'{q.text}: {n}' for q in requirements if (n := sum(not r[f'pass: {q.text}'] for r in failed))]
    if why:
        failed_entry = handles[list(STATUS).index('failed requirement')]
        failed_entry.set_label(failed_entry.get_label() + ''.join(f'\n    {w}' for w in why))
    bottom = _bottom_legend(fig, handles=handles, title='status (runs)', ncols=len(handles))
    top = _suptitle(fig, f'{name}: failure map of all {len(rows)} runs\n'
                         'axes: the dispersed parameters most correlated with failure (status other than ok)')
    return _arrange(fig, gs, grid, top, bottom)


# --- envelopes ---------------------------------------------------------------------------------------
def _quantiles(Y: np.ndarray, qs) -> list[np.ndarray]:
    """Per column of Y (runs by times), the quantiles qs of its values other than NaN (a run that ended),
    numpy's linear method, from one sort (np.nanpercentile goes column by column)."""
    S = np.sort(Y, axis=0)                       # NaN last
    n = (~np.isnan(Y)).sum(axis=0)
    out = []
    for q in qs:
        k = q * (n - 1)
        i = np.floor(k).astype(int)
        a = np.take_along_axis(S, i[None], 0)[0]
        b = np.take_along_axis(S, np.minimum(i + 1, n - 1)[None], 0)[0]
        out.append(a + (k - i) * (b - a))
    return out


def envelopes_figure(rows: list[dict], trajectory, name: str = '') -> Figure | None:
    """Pitch error and tip deflection over time: min-max and 5-95 % bands and the median of the runs with
    metric values and a trajectory (trajectory(index) -> dict or None, as store.trajectory), the WORST by
    each channel's peak metric drawn out, the axis spanning the bands. A diverged run with a trajectory is
    drawn up to its divergence (how far it leaves the axis in the legend); one without is counted in the
    title. Every divergence time is marked on the time axis."""
    by_index = {r['index']: r for r in rows}
    trajs = {r['index']: tr for r in rows if (tr := trajectory(r['index'])) is not None}
    if not trajs:
        return None
    full = {k: tr for k, tr in trajs.items() if by_index[k]['status'] in HAS_VALUE}
    cut = {k: tr for k, tr in trajs.items() if k not in full}
    missing = [r for r in rows if r['index'] not in trajs]
    t_div = _values([r for r in rows if r['status'] == 'diverged'], 'diverged_time')
    t_div = t_div[np.isfinite(t_div)]
    t_missing = _values([r for r in missing if r['status'] == 'diverged'], 'diverged_time')
    t_missing = t_missing[np.isfinite(t_missing)]
    t = max((tr['t'] for tr in (full or trajs).values()), key=len)
    fig, gs, grid = _figure((13, 8.5), 2, 1, sharex=True)
    legends = []
    for ax, (key, metric, what) in zip(grid[:, 0], CHANNELS):
        u = unit(metric)
        if full:       # on the longest run's times; a shorter run counts until its end
            Y = np.array([np.interp(t, tr['t'], tr[key], right=np.nan) for tr in full.values()])
            lo, p5, median, p95, hi = _quantiles(Y, (0, 0.05, 0.5, 0.95, 1))
            ax.fill_between(t, lo, hi, color='C0', alpha=0.2, label=f'min-max of {len(full)} runs')
            ax.fill_between(t, p5, p95, color='C0', alpha=0.4, label='5-95 %')
            ax.plot(t, median, color='C0', lw=1, label='median')
            bottom, top = float(lo.min()), float(hi.max())
            pad = 0.05 * (top - bottom) or 0.05 * max(abs(top), 1.0)
            ax.set_ylim(bottom - pad, top + pad)
        worst = sorted(full, key=lambda k: -_value(by_index[k], metric))[:WORST]
        for k, color in zip(worst, WORST_COLORS):
            ax.plot(full[k]['t'], full[k][key], color=color, lw=1,
                    label=f'run {k} ({by_index[k]["status"]})\n    {metric} = {_value(by_index[k], metric):.4g}')
        if cut:        # one artist for all, under the bands
            label = f'{len(cut)} diverged, up to divergence'
            y = np.concatenate([tr[key] for tr in cut.values()])
            if full and (y.min() < bottom - pad or y.max() > top + pad):
                label += f'\n    reaching {y.min():.3g} to {y.max():.3g} {u}, off the axis'
            ax.add_collection(LineCollection([np.column_stack([tr['t'], tr[key]]) for tr in cut.values()],
                                             colors='C3', linewidths=0.6, alpha=0.6, zorder=0.5, label=label))
        if t_div.size:
            ax.plot(t_div, np.zeros_like(t_div), ls='none', marker='|', ms=14, mew=1.5, color='C3',
                    transform=ax.get_xaxis_transform(), label=f'divergence times of the\n{t_div.size} diverged runs')
        ax.set_ylabel(f'{what} [{u}]')
        ax.grid(True, alpha=0.3)
        legends.append(ax.legend(loc='upper left', bbox_to_anchor=(1, 1), fontsize='small'))
    grid[1, 0].set_xlabel('t [s]')
    title = f'{name}: {len(full)} of {len(rows)} runs drawn as bands'
    counts = {s: sum(r['status'] == s for r in missing) for s in STATUS}
    if missing:
        title += '; not drawn (no trajectory kept): ' + ', '.join(
            f'{c} {s}' + (f' (at t = {t_missing.min():.3g} - {t_missing.max():.3g} s, median '
                          f'{np.median(t_missing):.3g} s)' if s == 'diverged' and t_missing.size else '')
            for s, c in counts.items() if c)
    right = max(_size(legend, fig.canvas.get_renderer())[0] for legend in legends) + 2 * PAD
    return _arrange(fig, gs, grid, _suptitle(fig, title), PAD, right, xbins=10)


# --- histograms --------------------------------------------------------------------------------------
def _edges(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """BINS bins over the values' range, each at least 1 % of the axis [lo, hi] (a narrow spread stays
    visible as one bar)."""
    a, b = float(x.min()), float(x.max())
    width = max((b - a) / BINS, (hi - lo) / 100) or max(abs(a), 1.0) / 100
    n = max(1, math.ceil((b - a) / width))
    c = (a + b) / 2
    return np.linspace(c - n * width / 2, c + n * width / 2, n + 1)


def _histogram(ax, rows: list[dict], column: str, bounds: list[float]) -> None:
    """Values of the runs that have them, stacked by status (one filled step outline per status), the
    axis spanning values and bounds."""
    x, st = _values(rows, column), _statuses(rows)
    ref = _reference(np.concatenate([x, bounds]))          # the axis spans both
    x, bounds = x - ref, [b - ref for b in bounds]
    groups = [x[(st == s) & np.isfinite(x)] for s in HAS_VALUE]
    finite = np.concatenate(groups)
    if finite.size:
        lo, hi = min([finite.min(), *bounds]), max([finite.max(), *bounds])
        edges = _edges(finite, lo, hi)
        base = np.zeros(len(edges) - 1)
        for s, g in zip(HAS_VALUE, groups):       # add_artist: Axes.stairs' autoscaling costs 15 times more
            top = base + np.histogram(g, edges)[0]
            ax.add_artist(StepPatch(top, edges, baseline=base, facecolor=STATUS[s]['color'], linewidth=0))
            base = top
        pad = 0.05 * (hi - lo) or 0.05 * max(abs(lo), 1.0)
        ax.set_xlim(lo - pad, hi + pad)
        ax.set_ylim(0, 1.05 * base.max())
    else:
        ax.text(0.5, 0.5, 'no finite values', transform=ax.transAxes, ha='center')
    for b in bounds:
        ax.axvline(b, **BOUND)
    ax.set_xlabel(_label(column, ref))
    ax.set_ylabel('runs')
    ax.grid(True, axis='y', alpha=0.3)


def _grid_figure(n: int, cols: int, size: tuple[float, float]):
    """A figure of n panels in rows of cols: (fig, gridspec, array of axes with None past the n-th, the n
    panels)."""
    nr, nc = math.ceil(n / cols), min(cols, n)
    fig = Figure(figsize=(size[0] * nc, size[1] * nr + 1.2), dpi=DPI)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(nr, nc)
    grid = np.full((nr, nc), None, dtype=object)
    for k in range(n):
        grid[k // nc, k % nc] = fig.add_subplot(gs[k // nc, k % nc])
    return fig, gs, grid, list(grid.ravel()[:n])


def _runs_with_values(rows: list[dict]) -> str:
    n = sum(r['status'] in HAS_VALUE for r in rows)
    absent = ', '.join(f'{c} {s}' for s, c in _counts(rows).items() if c and s in NO_VALUE)
    return f'{n} of {len(rows)} runs' + (f'; not drawn (no metric values): {absent}' if absent else '')


def _spread(rows: list[dict], column: str) -> str:
    """The values' range (digits enough to tell its ends apart) and the runs at inf, in words."""
    x = _values(rows, column)
    fin, inf, u = x[np.isfinite(x)], int(np.isinf(x).sum()), _unit_after(column)
    if not fin.size:
        text = 'no finite values'
    elif fin.min() == fin.max():
        text = f'every value {fin.min():.4g}{u}'
    else:
        d = max(4, math.ceil(math.log10(max(abs(fin.min()), abs(fin.max())) / (fin.max() - fin.min()))) + 2)
        text = f'values {fin.min():.{d}g} to {fin.max():.{d}g}{u}'
    return text + (f'; {inf} at inf, not drawn' if inf else '')


def histograms_figure(rows: list[dict], requirements, name: str = '') -> Figure | None:
    """One panel per requirement metric: its values stacked by status, its bounds, the passes of each of
    its requirements out of all runs, the values' range; the runs without a value counted."""
    reqs = _by_metric(requirements)
    if not reqs:
        return None
    fig, gs, grid, axes = _grid_figure(len(reqs), 2, (5.5, 3.8))
    for ax, (m, qs) in zip(axes, reqs.items()):
        _histogram(ax, rows, m, _bounds(qs))
        lines = [f'{q.text}: {sum(bool(r[f"pass: {q.text}"]) for r in rows)} of {len(rows)} pass' for q in qs]
        ax.set_title('\n'.join([*lines, _spread(rows, m)]), fontsize='medium')
    handles = _status_handles(rows, HAS_VALUE, bars=True) + [Line2D([], [], label='requirement bound', **BOUND)]
    bottom = _bottom_legend(fig, handles=handles, ncols=len(handles))
    top = _suptitle(fig, f'{name}: requirement metrics, {_runs_with_values(rows)}')
    return _arrange(fig, gs, grid, top, bottom, ybins=5, integer_y=True)


def metrics_figure(rows: list[dict], metrics: list[str], requirements, name: str = '') -> Figure | None:
    """A histogram of every other metric that varies over the runs, stacked by status."""
    reqs = _by_metric(requirements)
    cols = [m for m in metric_columns(rows, metrics) if m not in reqs]
    if not cols:
        return None
    fixed = []
    for m in metrics:
        x = _values(rows, m)
        x = np.unique(x[np.isfinite(x)])
        if m not in reqs and x.size == 1:
            fixed.append(f'{m} = {x[0]:.12g}{_unit_after(m)}')
    fig, gs, grid, axes = _grid_figure(len(cols), 3, (4.4, 3.2))
    for ax, m in zip(axes, cols):
        _histogram(ax, rows, m, [])
        ax.set_title(_spread(rows, m), fontsize='medium')
    bottom = _bottom_legend(fig, handles=_status_handles(rows, HAS_VALUE, bars=True), ncols=2)
    top = _suptitle(fig, f'{name}: other metrics, {_runs_with_values(rows)}'
                    + (f'\nthe same in every run (not drawn): {", ".join(fixed)}' if fixed else ''))
    return _arrange(fig, gs, grid, top, bottom, ybins=5, integer_y=True)


# --- scatter -----------------------------------------------------------------------------------------
def _scatter_bounds(bounds: list[float], y: np.ndarray) -> tuple[list[float], list[str]]:
    """The bounds within one spread of the finite values (drawn as lines), and notes on the other bounds
    and on the values at inf (not drawn)."""
    fin, inf = y[np.isfinite(y)], int(np.isinf(y).sum())
    notes = [f'{inf} at inf, not drawn'] if inf else []
    if not fin.size:
        return [], notes
    lo, hi = float(fin.min()), float(fin.max())
    lines = [b for b in bounds if hi > lo and lo - (hi - lo) <= b <= hi + (hi - lo)]
    notes += [f'bound {b:g} off scale {"↑" if b > hi else "↓"}' for b in bounds if b not in lines]
    return lines, notes


def scatter_figure(rows: list[dict], dispersed: list[str], requirements, name: str = '') -> Figure | None:
    """Each requirement metric (rows of panels; |metric| for an abs() requirement) against each numeric
    dispersed parameter (columns, most correlated with failure first), by status. Runs without a value
    are in a band above: a diverged run at its divergence time, an error at the band's foot."""
    reqs = _by_metric(requirements)
    params = [p for p, _ in failure_axes(rows, dispersed, None)]
    if not reqs or not params:
        return None
    st = _statuses(rows)
    band = bool(np.isin(st, NO_VALUE).any())
    nr, nc = len(reqs) + band, len(params)
    fig, gs, axes = _figure((3.1 * nc + 1.4, 2.3 * len(reqs) + 1.6 * band + 1.4), nr, nc,
                            [0.7] * band + [1.0] * len(reqs), sharex='col', sharey='row')
    t_div = _values(rows, 'diverged_time')
    div, err, has = st == 'diverged', st == 'error', np.isin(st, HAS_VALUE)
    ys = {}           # per metric: values (|values| for an abs() requirement), reference, bounds drawn, notes
    for m, qs in reqs.items():
        signed = not all(q.use_abs for q in qs)
        y = _values(rows, m) if signed else np.abs(_values(rows, m))
        ys[m] = (y, _reference(y[has]), *_scatter_bounds(_bounds(qs, signed), y[has]), signed)
    for j, p in enumerate(params):
        x = _values(rows, p)
        if band:
            ax = axes[0, j]
            ax.plot(x[div], t_div[div], ls='none', **STATUS['diverged'])
            ax.plot(x[err], np.full(int(err.sum()), 0.05), ls='none', transform=ax.get_xaxis_transform(),
                    **STATUS['error'])
            if div.any() and t_div[div].min() > 0 and t_div[div].max() >= 10 * t_div[div].min():
                ax.set_yscale('log')          # divergence times spanning decades
        for i, (m, (y, ref, lines, notes, signed)) in enumerate(ys.items(), start=band):
            ax = axes[i, j]
            for s in HAS_VALUE:
                ax.plot(x[st == s], y[st == s] - ref, ls='none', **STATUS[s])
            for b in lines:
                ax.axhline(b - ref, **BOUND)
            if j == 0:
                ax.set_ylabel(_label(m, ref, None if signed else f'|{m}|', sep='\n'))
                if notes:
                    ax.text(0.03, 0.95, '\n'.join(notes), transform=ax.transAxes, va='top', fontsize='small',
                            zorder=0)          # under the points: it hides none
        axes[-1, j].set_xlabel(_label(p))
    if band:
        axes[0, 0].set_ylabel(_label('diverged_time', value='diverged at', sep='\n'))
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    handles = _status_handles(rows) + [Line2D([], [], label='requirement bound', **BOUND)]
    bottom = _bottom_legend(fig, handles=handles, ncols=len(handles))
    shown = {p.split('[')[0] for p in params}
    left = [d for d in dispersed if d not in shown]
    top = _suptitle(fig, f'{name}: requirement metrics against the dispersed parameters, all {len(rows)} runs'
                    + ('; top band: the runs without metric values' if band else '')
                    + (f'\nnot shown (not numeric or constant): {", ".join(left)}' if left else ''))
    return _arrange(fig, gs, axes, top, bottom)


def _save(make, args, path: str) -> str | None:
    """Draw make(*args) into path; the path, None if there was nothing to draw."""
    fig = make(*args)
    if fig is None:
        return None
    fig.savefig(path, dpi=DPI, pil_kwargs={'compress_level': 1})     # ~10 % larger than level 6, ~2 times faster
    return path


def _save_all(jobs) -> list[str | None]:
    """_save of each job in turn (in the forked process)."""
    return [_save(*job) for job in jobs]


def write_all(store, rows, metrics, requirements, dispersed) -> list[str]:
    """Every figure into DIR/figures; the paths written. A forked process (nothing to import again) reads
    the trajectories and draws the envelopes and the histograms while this one draws the rest."""
    out_dir = os.path.join(store.path, 'figures')
    os.makedirs(out_dir, exist_ok=True)
    name = store.manifest.get('name', '')
    jobs = {'failure_map': (failure_map_figure, (rows, dispersed, requirements, name)),
            'envelopes': (envelopes_figure, (rows, store.trajectory, name)),
            'histograms': (histograms_figure, (rows, requirements, name)),
            'metrics': (metrics_figure, (rows, metrics, requirements, name)),
            'scatter': (scatter_figure, (rows, dispersed, requirements, name))}
    jobs = {stem: (*job, os.path.join(out_dir, f'{stem}.png')) for stem, job in jobs.items()}
    apart = ('envelopes', 'histograms')         # about half the work of a 1000-run campaign
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('fork')) as pool:
        future = pool.submit(_save_all, [jobs[stem] for stem in apart])
        made = {stem: _save(*job) for stem, job in jobs.items() if stem not in apart}
        made.update(zip(apart, future.result()))
    return [made[stem] for stem in jobs if made[stem]]
