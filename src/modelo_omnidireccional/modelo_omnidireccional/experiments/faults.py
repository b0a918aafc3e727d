"""`faults`: the square with the EKF in the loop under one injected fault per scenario.

Scenarios (the fault starts at FAULT_TIME s of sim time unless said otherwise):
    lidar_silent     no scan for 5 s
    nan_beams        10 % of the beams of every scan read NaN, the whole lap
    clutter          0.3 m cylinders 0.5 m from posts, a wall 0.3 m behind a post, a room
    encoder_glitch   one wheel's counter jumps by 5000 ticks and stays there
    lidar_latency    every scan delivered 100 ms after its stamp, the whole lap
    kidnap           the robot is pushed 0.3 m sideways (the encoders do not see it)
    kidnap_far       the robot is pushed 2 m (towards the arena's centre) and turned 2 rad
    cmd_silence      no follower: a Twist is published for CMD_SILENCE_AT s, then nothing;
                     the odometry node must stop the wheels within its cmd_timeout

Per scenario: `ate_rmse_m` and `max_error_m` (EKF position against the ground truth over the
run), `recovered_in_s` (after the fault ends: until the EKF error is back within the same
seed's fault-free run's envelope, its largest error from the fault's end on, or within
RECOVERED_M, whichever is larger, and stays there: the fault's effect, not the filter's
ordinary error; None for a fault that lasts the whole run), `passed`. The fault-free run of
the seed is run first (`fault_free`) whenever a scenario needs it. `--seeds A-B` runs every
scenario for each seed and reports each one per seed.
A scenario passes when every waypoint is reached (cmd_silence: the robot stops in time), the
ATE is at most ATE_GOAL_M and, where the fault ends, it recovers within RECOVERY_GOAL_S.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from ..launching import NODES, SIMULATOR
from ..nodelogic.messages import stamp_to_seconds
from . import plots
from .report import position_errors, rms, write_report
from .runner import (BASE_TOPICS, CMD_TIMEOUT, LiveRun, RunSpec, default_world, read_bag,
                     twists_of)

FAULT_TIME = 30.0          # [s] sim time of the fault (the lap takes about 90 s)
ATE_GOAL_M = 0.10
RECOVERED_M = 0.05
RECOVERY_GOAL_S = 10.0
CMD_SILENCE_AT = 6.0       # [s] after the start
COMMAND_PERIOD = 0.05      # [s] omni_odometry_node's default command_rate, 20 Hz
STOPPED_SPEED = 0.005      # [m/s] true body speed that counts as stopped
TOPICS = BASE_TOPICS + ('/robot/odometry_ekf', '/landmarks', '/trajectory/waypoints_reached',
                        '/robot/front_left_wheel/cmd_vel')


def scenarios() -> dict:
    """name -> (world faults and extras to merge, fault end time [s] or None, uses follower)."""
    return {
        'lidar_silent': ({'faults': {'scan_dropouts': [[FAULT_TIME, FAULT_TIME + 5.0]]}},
                         FAULT_TIME + 5.0, True),
        'nan_beams': ({'faults': {'nan_fraction': 0.1}}, None, True),
        'clutter': ({'cylinders': [[3.72, -0.82, 0.3], [0.62, 4.08, 0.3], [-4.02, 0.72, 0.3],
                                   [-0.62, -3.86, 0.3]],
                     'walls': [[3.6, 0.9, 3.6, 1.8],            # 0.3 m behind the post (3.30, 1.36)
                               [-5.5, -5.2, 5.5, -5.2], [5.5, -5.2, 5.5, 5.2],
                               [5.5, 5.2, -5.5, 5.2], [-5.5, 5.2, -5.5, -5.2]]},
                    None, True),
        'encoder_glitch': ({'faults': {'encoder_glitches': [
            {'time': FAULT_TIME, 'wheel': 1, 'offset': 5000, 'permanent': True}]}},
            FAULT_TIME, True),
        'lidar_latency': ({'faults': {'lidar_latency': 0.1}}, None, True),
        'kidnap': ({'faults': {'kicks': [{'time': FAULT_TIME, 'dx': 0.0, 'dy': 0.3,
                                          'dyaw_deg': 0.0}]}}, FAULT_TIME, True),
        # At FAULT_TIME the robot is on the square's bottom side, y = -2.0 (in process: near
        # x = -1.1 on seeds 0, 1, 5; x = 1.8 with 5 waypoints per side): a 2 m push straight
        # up lands inside the ring of posts, about 2 m from any of them.
        'kidnap_far': ({'faults': {'kicks': [{'time': FAULT_TIME, 'dx': 0.0, 'dy': 2.0,
                                              'dyaw_deg': math.degrees(2.0)}]}},
                       FAULT_TIME, True),
        'cmd_silence': ({}, None, False),
    }


def merged_world(changes: dict) -> dict:
    world = default_world()
    for key, value in changes.items():
        if isinstance(value, dict):
            world.setdefault(key, {}).update(copy.deepcopy(value))
        else:
            world[key] = copy.deepcopy(value)
    return world


def main(out: Path, args) -> dict:
    names = list(scenarios())
    if args.quick:
        names = ['kidnap', 'cmd_silence']
    seeds = getattr(args, 'seeds', None)
    if seeds:
        return run_seeds(out, names, seeds, rtf=args.rtf, sync=args.sync)
    return run(out, names, seed=args.seed, rtf=args.rtf, sync=args.sync)


def run_seeds(out: Path, names, seeds, *, rtf: float = 0.0, sync: bool = True,
              waypoints_per_side: int = 20) -> dict:
    """Every scenario for each seed (out/seed_N/...); which passed, per seed."""
    by_seed = {}
    for seed in seeds:
        by_seed[str(seed)] = run(out / f'seed_{seed}', names, seed=seed, rtf=rtf, sync=sync,
                                 waypoints_per_side=waypoints_per_side)
    passed = {name: [seed for seed, m in by_seed.items() if m['scenarios'][name]['passed']]
              for name in names}
    metrics = {'seeds': by_seed,
               'passed_seeds': {name: f'{len(ok)}/{len(by_seed)}' for name, ok in passed.items()},
               'all_passed': all(m['all_passed'] for m in by_seed.values())}
    lines = ['| seed | ' + ' | '.join(names) + ' |', '|---|' + '---|' * len(names)]
    for seed, m in by_seed.items():
        cells = []
        for name in names:
            r = m['scenarios'][name]
            rec = '' if r['recovered_in_s'] is None else f' ({r["recovered_in_s"]:.1f} s)'
            cells.append(('pass' if r['passed'] else '**fail**') + rec)
        lines.append(f'| {seed} | ' + ' | '.join(cells) + ' |')
    write_report(out, 'Faults on the square, per seed', metrics, [], notes='\n'.join(lines))
    return metrics


def run(out: Path, names, *, seed: int = 0, rtf: float = 0.0, sync: bool = True,
        waypoints_per_side: int = 20, fault_free: Path | None = None) -> dict:
    """fault_free: the directory of a lap already made without a fault, the same one
    `fault_free` would run (the `square` experiment's OUT, or a faults run's OUT/fault_free,
    of the same seed, square and sync): analysed instead of run again; anything else is
    refused (see check_fault_free)."""
    from std_msgs.msg import Int32
    table = scenarios()
    results = {}
    total = 4 * waypoints_per_side
    envelope = None
    if any(table[name][1] is not None and table[name][2] for name in names):
        names = ['fault_free'] + [name for name in names if name != 'fault_free']
    for name in names:
        changes, fault_end, follower = table.get(name, ({}, None, True))
        if name == 'fault_free' and fault_free is not None:
            lap = Path(fault_free)
            t0 = check_fault_free(lap, seed, sync, waypoints_per_side)
            results[name] = analyse(lap, t0, None, True, total, silence_at=0.0, sync=sync)
            envelope = (results[name]['error_t'], results[name]['error'])
            continue
        world = merged_world(changes)
        world['description'] = f'Default world with the fault scenario {name!r}'
        params = {'omni_sim': {'seed': seed}}
        if follower:
            executables = (SIMULATOR,) + tuple(NODES)
            params['trajectory_follower'] = {'waypoints_per_side': waypoints_per_side}
            spec = RunSpec(out_dir=out / name, executables=executables, record_topics=TOPICS,
                           duration=150.0, real_time_factor=rtf, sync=sync, pose_source='ekf',
                           params=params, world=world, label=f'faults {name}',
                           stop_when=lambda _t, latest: (
                               latest.get('/trajectory/waypoints_reached') is not None
                               and latest['/trajectory/waypoints_reached'].data >= total),
                           watch_topics={'/trajectory/waypoints_reached': Int32})
        else:
            executables = (SIMULATOR, 'omni_odometry_node', 'laser_detector_node', 'ekf_node')
            spec = RunSpec(out_dir=out / name, executables=executables,
                           record_topics=tuple(t for t in TOPICS
                                               if t != '/trajectory/waypoints_reached'),
                           duration=CMD_SILENCE_AT + 4.0, real_time_factor=rtf, sync=sync, params=params,
                           world=world, label=f'faults {name}',
                           twist_schedule=[(0.0, 0.2, 0.0, 0.0), (CMD_SILENCE_AT, None)])
        record = LiveRun(spec).execute()
        results[name] = analyse(out / name, record.t0, fault_end, follower, total,
                                silence_at=record.t0 + CMD_SILENCE_AT, sync=sync,
                                envelope=envelope)
        if name == 'fault_free':
            envelope = (results[name]['error_t'], results[name]['error'])
    metrics = {'scenarios': results,
               'goals': {'ate_rmse_m': ATE_GOAL_M, 'recovered_m': RECOVERED_M,
                         'recovered_in_s': RECOVERY_GOAL_S, 'cmd_timeout_s': CMD_TIMEOUT},
               'all_passed': all(r['passed'] for r in results.values())}
    lines = ['| scenario | passed | ATE RMSE [m] | max error [m] | recovered in [s] | notes |',
             '|---|---|---|---|---|---|']
    for name, r in results.items():
        rec = '-' if r['recovered_in_s'] is None else f'{r["recovered_in_s"]:.2f}'
        lines.append(f'| {name} | {"yes" if r["passed"] else "**no**"} | '
                     f'{r["ate_rmse_m"]:.4f} | {r["max_error_m"]:.4f} | {rec} | '
                     f'{r.get("note", "")} |')
    written = [_plot(out, results)]
    stop_goal = (f'wheels commanded to zero {CMD_TIMEOUT + COMMAND_PERIOD:g} s after the last '
                 f'Twist: cmd_timeout {CMD_TIMEOUT} s, then the first tick of the 20 Hz command '
                 'timer (lock-step: exact, on sim time)') if sync else (
        f'wheels commanded to zero within cmd_timeout {CMD_TIMEOUT} s + one 50 ms command '
        'period + two /clock steps + two DDS deliveries (wall time: the largest step and '
        'delivery seen around the event are used)')
    write_report(out, 'Faults on the square (EKF in the loop)', metrics, written, notes=(
        f'Faults at {FAULT_TIME:g} s of sim time. Goals: ATE <= {ATE_GOAL_M} m; where the fault '
        f'ends, the error back within the fault-free run\'s envelope (or {RECOVERED_M} m, the '
        f'larger) within {RECOVERY_GOAL_S:g} s; cmd_silence: '
        f'{stop_goal}.\n\n' + '\n'.join(lines)))
    return metrics


def check_fault_free(path: Path, seed: int, sync: bool, waypoints_per_side: int) -> float:
    """The sim time [s] the lap at `path` started at, once its inputs are those of the
    fault-free scenario: the default world (no world of its own, or one equal to the default
    but for its description), this seed, the default square with these waypoints, the EKF in
    the loop, lock-step or not as asked. Else ExperimentError, naming the difference."""
    import json

    import yaml

    from .runner import ExperimentError
    from ..core.trajectory import SquareConfig
    try:
        run_info = json.loads((path / 'run.json').read_text())
        t0 = float(run_info['t0_s'])
        params = yaml.safe_load((path / 'params.yaml').read_text()) or {}
        sim = params.get('omni_sim', {}).get('ros__parameters', {})
        follower = params.get('trajectory_follower', {}).get('ros__parameters', {})
        world = None
        if 'world' in sim:
            world = yaml.safe_load(Path(sim['world']).read_text()) or {}
            world.pop('description', None)
    except (OSError, ValueError, KeyError, TypeError, AttributeError, yaml.YAMLError) as exc:
        raise ExperimentError(f'faults: {path} is not a run of the square (run.json, '
                              f'params.yaml and its world): {exc}') from None
    default_half_side = SquareConfig().half_side
    expected = default_world()
    expected.pop('description', None)
    differences = [what for what, same in (
        (f'seed {sim.get("seed")!r}, not {seed}', sim.get('seed') == seed),
        (f'{follower.get("waypoints_per_side")!r} waypoints a side, not {waypoints_per_side}',
         follower.get('waypoints_per_side') == waypoints_per_side),
        (f'half side {follower.get("half_side", default_half_side)!r} m, not the default',
         follower.get('half_side', default_half_side) == default_half_side),
        ('a world that is not the default one', world is None or world == expected),
        (f'pose source {run_info.get("pose_source")!r}, not the EKF',
         run_info.get('pose_source') == 'ekf'),
        (f'sync {run_info.get("sync")!r}, not {sync}', run_info.get('sync') == sync),
        (f'{run_info.get("robots")!r} robots, not one', run_info.get('robots', 1) == 1),
        ('no bag', (path / 'bag').is_dir()),
    ) if not same]
    if differences:
        raise ExperimentError(f'faults: {path} is not the fault-free lap of this run: '
                              + '; '.join(differences))
    return t0


def analyse(out: Path, t0: float, fault_end, follower: bool, total: int,
            silence_at: float, sync: bool = True, envelope=None) -> dict:
    """envelope: (t, error) of the same seed's fault-free run, for the recovery threshold."""
    data = read_bag(out / 'bag')
    timeline = data.timeline()
    truth, ekf = timeline.ground_truth(), timeline.ekf()
    t, err = position_errors(ekf, truth)
    keep = t >= t0
    t, err = t[keep], err[keep]
    result = {'ate_rmse_m': rms(err), 'max_error_m': float(np.max(err)),
              'recovered_in_s': None, 'error_t': t, 'error': err}
    passed = result['ate_rmse_m'] <= ATE_GOAL_M
    if fault_end is not None:
        after = t >= fault_end
        threshold = RECOVERED_M
        if envelope is not None:
            base_t, base_err = envelope
            later = base_err[base_t >= fault_end]
            if later.size:
                threshold = max(threshold, float(later.max()))
        result['recovery_threshold_m'] = threshold
        above = np.flatnonzero(after & (err > threshold))
        if above.size == 0:
            result['recovered_in_s'] = 0.0
        elif above[-1] + 1 < t.size:
            result['recovered_in_s'] = float(t[above[-1] + 1] - fault_end)
        else:
            result['recovered_in_s'] = float('inf')
        passed &= result['recovered_in_s'] <= RECOVERY_GOAL_S
    if follower:
        reached = [m.data for _, m in data.get('/trajectory/waypoints_reached')]
        result['waypoints_reached'] = max(reached) if reached else 0
        passed &= result['waypoints_reached'] >= total
    else:
        # From the last Twist (its reception in the bag, sim time) the wheels must be commanded
        # to zero within cmd_timeout (+ a command period); the body then stops.
        commands = data.get('/robot/cmd_vel')
        silence_at = commands[-1][0] if commands else silence_at
        wheel = data.get('/robot/front_left_wheel/cmd_vel')
        zero_after = [ts for ts, m in wheel if ts >= silence_at and m.data == 0.0]
        result['wheels_zero_in_s'] = (float(zero_after[0] - silence_at) if zero_after
                                      else None)
        tt, v = twists_of(data, '/robot/ground_truth')
        stopped = [ts for ts, speed in zip(tt, np.hypot(v[:, 0], v[:, 1]))
                   if ts >= silence_at and speed < STOPPED_SPEED]
        result['stopped_in_s'] = float(stopped[0] - silence_at) if stopped else None
        result['note'] = (f'wheels zero {_seconds(result["wheels_zero_in_s"])}, body stopped '
                          f'{_seconds(result["stopped_in_s"])} after the last Twist')
        if sync:
            # Every message of an instant is taken before the clock moves: the Twist reaches
            # the node and the zero command the recorder at the instants they were sent.
            result['allowance_s'] = CMD_TIMEOUT + COMMAND_PERIOD
        else:
            result['clock_step_s'] = largest_clock_step(data, silence_at)
            result['delivery_latency_s'] = largest_delivery_latency(data, silence_at)
            result['allowance_s'] = stop_allowance(result['clock_step_s'],
                                                   result['delivery_latency_s'])
        passed &= (result['wheels_zero_in_s'] is not None
                   and result['wheels_zero_in_s'] <= result['allowance_s'] + 1e-6)
    result['passed'] = bool(passed)
    return result


def stop_allowance(clock_step: float, latency: float = 0.0) -> float:
    """On wall time: cmd_timeout, plus one 50 ms wheel-command period (the node checks the
    timeout at its command rate), plus two steps of /clock (clock_step: the largest one seen around the
    event): one for the odometry node's sim-time timer, one for the recorder's stamps, both of
    which only move when /clock does; plus two DDS deliveries (latency: the largest seen
    around the event), the last Twist's to the node and the zero command's to the recorder.
    Nominally a step is 10 ms x rtf of sim time and a delivery a few ms x rtf; on a busy
    machine both grow, and the bag's stamps are only that fine."""
    return CMD_TIMEOUT + COMMAND_PERIOD + 2.0 * clock_step + 2.0 * latency


def largest_clock_step(data, around: float, window: float = 1.0) -> float:
    """[s] largest jump of the recorded /clock within `window` of `around` (sim time)."""
    times = [stamp_to_seconds(m.clock) for _, m in data.get('/clock')]
    steps = [b - a for a, b in zip(times, times[1:]) if abs(b - around) <= window]
    return max(steps) if steps else 0.0


def largest_delivery_latency(data, around: float, window: float = 1.0) -> float:
    """[s] largest delay, in sim time, from a ground-truth message's stamp (the simulator's
    clock when it published it) to its reception by the recorder, within `window` of
    `around`: how late messages were delivered at that moment of the run."""
    late = [ts - stamp_to_seconds(m.header.stamp)
            for ts, m in data.get('/robot/ground_truth') if abs(ts - around) <= window]
    return max(0.0, max(late)) if late else 0.0


def _seconds(value) -> str:
    return 'never' if value is None else f'{value:.2f} s'


def _plot(out: Path, results: dict) -> str:
    plt = plots._plt()
    fig, ax = plt.subplots(figsize=(10, 5))
    for n, (name, r) in enumerate(results.items()):
        ax.plot(r['error_t'] - r['error_t'][0], r['error'], color=f'C{n}', lw=1, label=name)
    ax.axhline(RECOVERED_M, color='k', ls=':', lw=1, label=f'{RECOVERED_M} m')
    ax.axvline(FAULT_TIME, color='0.5', ls='--', lw=1, label='fault')
    ax.set_xlabel('time since start [s]')
    ax.set_ylabel('EKF position error [m]')
    ax.set_title('Faults: EKF error against ground truth, per scenario')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    name = plots.save(fig, out, 'errors.png')
    for r in results.values():   # series are for the plot only, not metrics.json
        r.pop('error_t')
        r.pop('error')
    return name

