"""config/foxglove_layout.json: a Foxglove layout whose every panel, topic and message path resolves
in a bag recorded by `flexsat sil` (bags/sample_A1), decoded with mcap-ros2-support; and the layout
README's sed command writes for a namespace (/sat1), whose topics are the same under the namespace.

Message paths use the part of Foxglove's syntax the layout needs: ``/topic.field.field[index]``
(negative indices count from the end). A JointState path ``.position[i]`` (or velocity, effort)
is labelled with the joint's name first (``tip``, ``ky_hat``, ...), and that must be the joint
found at ``.name[i]`` in every message, so a label cannot drift from what it plots.
"""
import json
import math
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from flexsat_ros import interface

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / 'config' / 'foxglove_layout.json'
NAMESPACE = '/sat1'     # the namespace of README's example
BAG = REPO / 'bags' / 'sample_A1'
STEP = re.compile(r'\.([A-Za-z_]\w*)|\[(-?\d+)\]')
JOINT_FIELDS = ('position', 'velocity', 'effort')


def parse_path(path: str) -> tuple[str, list]:
    """'/t/x.a.b[2]' -> ('/t/x', ['a', 'b', 2]); AssertionError for syntax outside that subset."""
    topic, dot, rest = path.partition('.')
    assert topic.startswith('/') and dot, f'{path!r}: expected /topic.field...'
    steps, pos = [], 0
    rest = '.' + rest
    while pos < len(rest):
        match = STEP.match(rest, pos)
        assert match, f'{path!r}: cannot read {rest[pos:]!r}'
        steps.append(match.group(1) if match.group(1) else int(match.group(2)))
        pos = match.end()
    return topic, steps


def resolve(msg, steps: list):
    value = msg
    for step in steps:
        value = value[step] if isinstance(step, int) else getattr(value, step)
    return value


def panel_paths(layout: dict) -> list[tuple[str, dict]]:
    """(panel id, path entry) of every Plot path in the layout."""
    out = []
    for panel_id, config in layout['configById'].items():
        assert panel_id.split('!')[0] == 'Plot', f'{panel_id}: only Plot panels are checked here'
        assert config['paths'], f'{panel_id} plots nothing'
        out += [(panel_id, entry) for entry in config['paths']]
    return out


def mosaic_leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert node['direction'] in ('row', 'column'), node
    return mosaic_leaves(node['first']) + mosaic_leaves(node['second'])


def readme_namespace_command() -> list[str]:
    """README's command writing the layout for NAMESPACE, as argv without its output redirection."""
    lines = [ln.strip() for ln in (REPO / 'README.md').read_text(encoding='utf-8').splitlines()
             if ln.strip().startswith('sed ') and 'foxglove_layout.json' in ln]
    assert len(lines) == 1, f'expected one sed line for the layout in README.md, found {lines}'
    argv = shlex.split(lines[0])
    assert argv[-2] == '>' and NAMESPACE in argv[1], argv
    return argv[:-2]


@pytest.fixture(scope='module')
def layout() -> dict:
    return json.loads(LAYOUT.read_text(encoding='utf-8'))


@pytest.fixture(scope='module')
def layouts(layout) -> dict[str, dict]:
    """namespace -> layout: '/' as shipped, NAMESPACE as README's command writes it (run from the repo)."""
    out = subprocess.run(readme_namespace_command(), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return {'/': layout, NAMESPACE: json.loads(out.stdout)}


def in_root(topic: str, ns: str) -> str:
    """The bag topic of ``topic`` without the namespace ``ns`` (the sample bag's are in '/')."""
    if ns == '/':
        return topic
    assert topic.startswith(ns + '/'), f'{topic} is not in {ns}'
    return topic[len(ns):]


@pytest.fixture(scope='module')
def bag_messages(layout) -> dict[str, list]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    topics = {parse_path(entry['value'])[0] for _, entry in panel_paths(layout)}
    out = {topic: [] for topic in topics}
    for mcap_file in sorted(BAG.glob('*.mcap')):
        with open(mcap_file, 'rb') as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, _, msg in reader.iter_decoded_messages(topics=sorted(topics)):
                out[channel.topic].append(msg)
    return out


def test_layout_is_a_foxglove_layout(layout):
    assert set(layout) >= {'configById', 'layout', 'globalVariables', 'userNodes', 'playbackConfig'}
    leaves = mosaic_leaves(layout['layout'])
    assert sorted(leaves) == sorted(layout['configById']), 'the mosaic must show every panel once'
    titles = ' '.join(c['title'].lower() for c in layout['configById'].values())
    for subject in ('pitch', 'reference', 'tracking error', 'torque', 'tip', 'gain', 'modes'):
        assert subject in titles, f'no panel about {subject}'
    for _, entry in panel_paths(layout):
        assert entry['enabled'] is True and entry['label']
        assert entry['timestampMethod'] == 'headerStamp'   # sim time, the stamps the nodes set


@pytest.mark.parametrize('ns', ['/', NAMESPACE])
def test_layout_topics_are_the_interface_topics(layouts, ns):
    loop = {'/' + t.name.lstrip('/'): t for t in interface.LOOP_TOPICS}
    for _, entry in panel_paths(layouts[ns]):
        topic, _ = parse_path(entry['value'])
        assert in_root(topic, ns) in loop, f'{entry["value"]}: {topic} is not a loop topic in {ns}'


def test_the_namespaced_layout_differs_only_in_its_topics(layouts):
    root, spaced = layouts['/'], json.loads(json.dumps(layouts[NAMESPACE]))
    for (_, ours), (_, theirs) in zip(panel_paths(root), panel_paths(spaced), strict=True):
        assert theirs['value'] == NAMESPACE + ours['value']
        theirs['value'] = ours['value']
    assert spaced == root


@pytest.mark.parametrize('ns', ['/', NAMESPACE])
def test_every_path_resolves_to_a_finite_number_in_a_recorded_bag(layouts, bag_messages, ns):
    """In the sample bag; a NAMESPACE path on the bag's topic without the namespace (a bag recorded in
    NAMESPACE holds the same messages there)."""
    for panel_id, entry in panel_paths(layouts[ns]):
        topic, steps = parse_path(entry['value'])
        messages = bag_messages[in_root(topic, ns)]
        assert messages, f'{panel_id}: {topic} has no message in {BAG}'
        for msg in messages:
            try:
                value = resolve(msg, steps)
            except (AttributeError, IndexError, TypeError) as exc:
                pytest.fail(f'{panel_id}: {entry["value"]} does not resolve in {topic}: {exc!r}')
            assert isinstance(value, (int, float)) and not isinstance(value, bool), \
                f'{entry["value"]} gives {value!r}, not a number to plot'
            assert math.isfinite(value), f'{entry["value"]} = {value}'


def test_joint_paths_are_labelled_with_the_joint_they_plot(layout, bag_messages):
    expected_names = {'/' + interface.CONTROLLER_STATE.name: list(interface.CONTROLLER_STATE_NAMES),
                      '/' + interface.MEASUREMENT.name: [interface.MEASUREMENT_JOINT]}
    checked = 0
    for panel_id, entry in panel_paths(layout):
        topic, steps = parse_path(entry['value'])
        if len(steps) != 2 or steps[0] not in JOINT_FIELDS:
            continue
        for msg in bag_messages[topic]:
            names = list(msg.name)
            if topic == '/' + interface.TRUTH.name:
                assert names == interface.truth_names(len(names) - 3)
            else:
                assert names == expected_names[topic]
            assert entry['label'].split()[0] == names[steps[1]], \
                f'{panel_id}: {entry["value"]} is joint {names[steps[1]]!r}, labelled {entry["label"]!r}'
        checked += 1
    assert checked >= 10
