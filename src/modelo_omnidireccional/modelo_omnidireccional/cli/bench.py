"""./omni bench [--json] [--quick] [--no-graph]: the measured speed of the core and of the node
graph, each figure against its goal, and the checks of the outputs it timed.
./omni bench --memory [S]: instead, what the EKF node's localization holds over S simulated
seconds (default an hour), tracking and LOST (bench/memory.py; tens of minutes).

The measurements live in modelo_omnidireccional.bench (importable; see its docstring for what
each figure is). Benchmarks report: the exit status is 1 only when a check of the outputs
failed (a fast path that changes results is a bug), never because of a timing.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

# key -> (label, unit, digits) for the table; the order is bench.KEYS'.
_LABELS = {
    'pipeline_rtf': ('pipeline, one lap with EKF feedback: sim s / wall s', '', 1),
    'ekf_predict_us': ('EKF predict (seed model)', 'us', 1),
    'ekf_update_us': ('EKF update per landmark, with association', 'us', 1),
    'ekf_update_default_us': ('EKF update per landmark, default filter (6 states, gated)',
                              'us', 1),
    'filterpy_update_us': ('filterpy EKF update per landmark, post given', 'us', 1),
    'filterpy_speed_ratio': ('ours / filterpy, update', '', 2),
    'filterpy_max_abs_diff': ('max |ours - filterpy| posterior', '', None),
    'detector_us_683': ('detector circle fit per scan, 683 beams', 'us', 0),
    'detector_us_2880': ('detector circle fit per scan, 2880 beams', 'us', 0),
    'centroid_us_683': ('detector centroid per scan, 683 beams', 'us', 0),
    'graph_rtf_lockstep': ('DDS graph in lock-step, as fast as it goes: sim s / wall s', '', 2),
    'graph_messages_per_sim_s': ('DDS messages per sim second, lock-step', '', 0),
    'graph_messages_per_sim_s_wall': ('DDS messages per sim second, wall time at 4x', '', 0),
    'graph_latency_ms_p50': ('DDS scan -> EKF output in lock-step, median', 'ms', 1),
    'graph_latency_ms_p99': ('DDS scan -> EKF output in lock-step, 99th percentile', 'ms', 1),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--json', action='store_true',
                        help='print one JSON object (the figures, checks and machine) instead '
                             'of the table')
    parser.add_argument('--quick', action='store_true',
                        help='fewer repeats and a shorter DDS run (seconds instead of a minute)')
    parser.add_argument('--no-graph', action='store_true',
                        help='skip the DDS part (starting the five node processes)')
    parser.add_argument('--graph-seconds', type=float, default=None, metavar='S',
                        help='wall seconds of DDS collection (default 20, 8 with --quick)')
    parser.add_argument('--memory', type=float, nargs='?', const=3600.0, default=None,
                        metavar='S',
                        help='instead of the speed figures: the memory the EKF node\'s '
                             'localization holds over S simulated seconds (default 3600), '
                             'tracking and LOST, sampled 12 times (tens of minutes)')


def _format(value, unit: str = '', digits=None) -> str:
    if value is None:
        return '-'
    if digits is None:
        text = f'{value:.3g}'
    else:
        text = f'{value:.{digits}f}'
    return f'{text} {unit}'.strip()


def _goal_text(key: str) -> str:
    from ..bench import GOALS
    if key not in GOALS:
        return ''
    comparison, goal = GOALS[key]
    return f'{comparison} {goal:g}'


def table(results: dict) -> str:
    """The human-readable report of bench.run()'s results."""
    from ..bench import KEYS, goal_met

    rows = [('figure', 'value', 'goal', 'met')]
    for key in KEYS:
        if key in _LABELS:
            label, unit, digits = _LABELS[key]
            met = goal_met(key, results.get(key))
            rows.append((f'{label} [{key}]', _format(results.get(key), unit, digits),
                         _goal_text(key), '' if met is None else ('met' if met else 'NOT MET')))
        elif key == 'scaling':
            for item, figures in results['scaling'].items():
                times = ', '.join(f'{n}: {_format(us, "us", 0)}'
                                  for n, us in figures['us'].items())
                rows.append((f'{item} vs posts [scaling]', times,
                             f'exponent {figures["exponent"]:.2f}', ''))
        elif key == 'rss_mb':
            memory = results.get('rss_mb') or {}
            for name, mb in memory.items():
                rows.append((f'resident memory {name} [rss_mb]', _format(mb, 'MiB', 1), '', ''))
            if not memory:
                rows.append(('resident memory per node [rss_mb]', '-', '', ''))
    extra = [('ekf_update_known_post_us', 'EKF update per landmark, post given (as filterpy)',
              'us', 1),
             ('filterpy_speed_ratio_known_post', 'ours / filterpy, both post given', '', 2),
             ('filterpy_predict_us', 'filterpy EKF predict', 'us', 1)]
    for key, label, unit, digits in extra:
        if key in results:
            rows.append((f'{label} [{key}]', _format(results[key], unit, digits), '', ''))
    loc = results.get('localization')
    if loc:
        rows.append(('global search per scan, CPU p95 / max, at a 40 us loop [localization]',
                     f'{_format(loc["search_cpu_ms_p95_at_40us"], "ms", 1)} / '
                     f'{_format(loc["search_cpu_ms_max_at_40us"], "ms", 1)}', '<= 20 ms',
                     'met' if loc['search_goal_met'] else 'NOT MET'))
        rows.append(('tracking with the global layer / plain EKF, per scan / per odometry',
                     f'{loc["tracking_scan_ratio"]:.2f} / {loc["tracking_odometry_ratio"]:.2f}',
                     '<= 1.10', 'met' if loc['tracking_goal_met'] else 'NOT MET'))
    for name, graph in (('lock-step', results.get('graph')),
                        ('wall time at 4x', results.get('graph_wall'))):
        if not graph:
            continue
        rows.append((f'DDS {name}: EKF output after the scan\'s /landmarks, median / p99',
                     f'{_format(graph["latency_landmarks_ms_p50"], "ms", 1)} / '
                     f'{_format(graph["latency_landmarks_ms_p99"], "ms", 1)}', '', ''))
        rows.append((f'DDS {name}: real-time factor seen / scans answered',
                     f'{_format(graph["real_time_factor_seen"], "", 2)} / '
                     f'{graph["answered"]} of {graph["scans"]}', '', ''))
        busiest = sorted(graph['messages_by_topic'].items(), key=lambda kv: -kv[1])[:6]
        rows.append((f'DDS {name}: busiest topics, messages per sim second',
                     ', '.join(f'{t} {n:.0f}' for t, n in busiest), '', ''))
    viewer = results.get('viewer') or {}
    if viewer:
        rows.append(('DDS lock-step: real-time factor without / with the live viewer',
                     f'{_format(viewer.get("rtf_without"), "", 2)} / '
                     f'{_format(viewer.get("rtf_with"), "", 2)}', '', ''))
        rows.append(('live viewer: publication -> client, median / p99',
                     f'{_format(viewer.get("latency_ms_p50"), "ms", 1)} / '
                     f'{_format(viewer.get("latency_ms_p99"), "ms", 1)}', '', ''))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = ['  '.join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip()
             for row in rows]
    lines.insert(1, '  '.join('-' * width for width in widths))
    lines.append('')
    profile = results.get('pipeline_profile')
    if profile:
        lines.append(f'where a lap\'s time goes (cProfile, cumulative, {profile["total_s"]:.2f} s '
                     'profiled):')
        for label, seconds, share in profile['stages']:
            lines.append(f'  {label:<52} {seconds:6.2f} s  {share * 100:4.0f} %')
        lines.append('')
    failed = [(name, c['detail']) for name, c in results['checks'].items() if not c['passed']]
    lines.append(f'output checks: {len(results["checks"]) - len(failed)} of '
                 f'{len(results["checks"])} passed')
    for name, detail in failed:
        lines.append(f'  FAILED {name}: {detail}')
    machine = results['machine']
    lines.append(f'machine: {machine["cpus"]} CPUs, Python {machine["python"]}, numpy '
                 f'{machine["numpy"]}, filterpy {machine["filterpy"]}, load average '
                 f'{machine["load_average"][0]:.2f} at start, '
                 f'{machine["load_average_end"][0]:.2f} at end; medians of '
                 f'{results["settings"]["repeats"]} repeats '
                 f'({results["settings"]["pipeline_repeats"]} for the pipeline)')
    reference = machine.get('reference_us')
    if reference:
        lines.append(f'machine speed: {reference["numpy_call"]:.2f} us per small numpy call, '
                     f'{reference["python_loop"]:.1f} us per 1000-step Python float loop '
                     '(compare these before comparing figures across machines)')
    return '\n'.join(lines)


def _json_safe(value):
    """NaN/inf are not JSON: written as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def memory_table(results: dict) -> str:
    rows = [('mode', 'held at each sample [MiB]', 'growth', 'goal', 'met', 'states')]
    for mode in ('tracking', 'lost'):
        r = results[mode]
        states = ', '.join(f'{k} {v:.0%}' for k, v in sorted(r['states'].items()))
        rows.append((mode, ' '.join(f'{v:.2f}' for v in r['retained_mib']),
                     f'{r["growth_mib"]:+.2f} MiB', f'<= {results["goal_mib"]:g} MiB',
                     'met' if r['growth_mib'] <= results['goal_mib'] else 'NOT MET',
                     f'{states}; {r["searches"]} searches; {r["wall_s"]:.0f} s wall'))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ['  '.join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip()
             for row in rows]
    lines.insert(1, '  '.join('-' * width for width in widths))
    lines.append(f'samples every {results["sim_seconds"] / len(results["tracking"]["t_s"]):g} s '
                 f'of {results["sim_seconds"]:g} s simulated; growth: last sample minus the one '
                 'at 1/6 of the run')
    return '\n'.join(lines)


def main(args: argparse.Namespace) -> int:
    import dataclasses

    from .. import bench

    memory = getattr(args, 'memory', None)
    if memory is not None:
        if not (math.isfinite(memory) and memory >= 60.0):
            print(f'omni bench: --memory needs at least 60 simulated seconds, got '
                  f'{memory!r}', file=sys.stderr)
            return 2
        from ..bench.memory import bench_memory
        results = bench_memory(memory, samples=12,
                               progress=lambda text: print(f'omni bench: {text}',
                                                           file=sys.stderr, flush=True))
        print(json.dumps(_json_safe(results), indent=2) if args.json else memory_table(results))
        return 0

    settings = bench.Settings.quick() if args.quick else bench.Settings()
    if args.graph_seconds is not None:
        if not (math.isfinite(args.graph_seconds) and args.graph_seconds > 0):
            print(f'omni bench: --graph-seconds must be positive, got {args.graph_seconds!r}',
                  file=sys.stderr)
            return 2
        settings = dataclasses.replace(settings, graph_seconds=args.graph_seconds)
    results = bench.run(settings, graph=not args.no_graph,
                        progress=lambda text: print(f'omni bench: {text}', file=sys.stderr,
                                                    flush=True))
    if args.json:
        print(json.dumps(_json_safe(results), indent=2, allow_nan=False))
    else:
        print(table(results))
    return 0 if results['checks_passed'] else 1
