"""Does the closed-loop drivable-area check (DAC) hold on a suite's road? Scored on drivers that never leave it.

The IDM/MOBIL profiles follow lanes, so every frame the closed-loop DAC check
(:func:`trajhf_rl.envs.closed_loop._offroad`: a corner of the ego's box on no lane) flags while one of
them drives is a false alarm of the check on that road. Per suite and profile, over seeded episodes
(the closed-loop episodes' warm-up, then the profile): the share of episodes with a flagged frame and
the share of flagged frames, counted on the road (the ego's front before :func:`road_end_x`) and past
its end, where the closed-loop episode now stops (docs/closed_loop.md).

Usage:
    python benchmarks/dac_reference.py --suites highway highway-dense merge --episodes 20 --duration 20
"""

from __future__ import annotations

import argparse

import numpy as np

from trajhf_rl.data.highway import install_ego, make_env
from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
from trajhf_rl.envs.closed_loop import profile_rollout, road_end_x


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="+", default=["highway", "highway-dense", "merge"])
    ap.add_argument("--profiles", nargs="+", default=["normal", "aggressive", "defensive"])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds after the warm-up")
    args = ap.parse_args(argv)
    rows = []
    print(
        "| suite | road end x (m) | profile | episodes | reaching the end | on the road: episodes flagged "
        "| frames flagged | past the end: frames flagged |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.suites:
        suite = ScenarioSuite.load(name)
        env = make_env(suite, 0)
        road, _ = install_ego(env, StyleProfile.load("normal"))
        end = road_end_x(road)
        env.close()
        start = int(round(suite.warmup_s * suite.simulation_frequency))
        frames = start + int(round(args.duration * suite.simulation_frequency)) + 1
        for prof in args.profiles:
            on_ep, on_fr, past_fr, reach = [], [], [], []
            for seed in range(args.episodes):
                r = profile_rollout(
                    suite, seed, StyleProfile.load(prof), frames, warmup=StyleProfile.load("normal"), switch_frame=start
                )
                drive = slice(start, None)
                off, x = r["offroad"][drive], r["x"][drive]
                on = x + 2.5 < end  # the ego's front (5 m vehicles) before the road's end
                on_ep.append(bool(off[on].any()))
                on_fr.append(off[on])
                past_fr.append(off[~on])
                reach.append(bool((~on).any()))
            on_all, past_all = np.concatenate(on_fr), np.concatenate(past_fr)
            row = {
                "suite": name,
                "road_end_x": end,
                "profile": prof,
                "episodes": args.episodes,
                "reaching_end": float(np.mean(reach)),
                "episodes_flagged_on_road": float(np.mean(on_ep)),
                "frames_flagged_on_road": float(on_all.mean()) if len(on_all) else float("nan"),
                "frames_flagged_past_end": float(past_all.mean()) if len(past_all) else float("nan"),
            }
            rows.append(row)
            past = "-" if np.isnan(row["frames_flagged_past_end"]) else f"{row['frames_flagged_past_end']:.3f}"
            print(
                f"| {name} | {end:.0f} | {prof} | {args.episodes} | {row['reaching_end']:.2f} | "
                f"{row['episodes_flagged_on_road']:.2f} | {row['frames_flagged_on_road']:.4f} | {past} |",
                flush=True,
            )
    return rows


if __name__ == "__main__":
    main()
