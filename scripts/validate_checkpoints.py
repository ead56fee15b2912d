"""Compare checkpoints on KITTI-protocol pairs of the *validation* seeds (900-902), never the held-out test seeds.

The trainer validates on 16 pairs, too few to tell two good checkpoints apart; this picks the one to ship on every
~10 m pair of three 150-frame validation sequences (generated once under --work), with the paper's SVD-last
pipeline (``hd2reg.refine: none``, the network's own accuracy) and with the default GICP refinement.

    .venv/bin/python scripts/validate_checkpoints.py hd2reg_ros/weights/hd2reg_lidar.pt runs/lidar_ft/best.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hd2reg_ros.config import Config
from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.synthetic.world import generate_sequence
from hd2reg_ros.eval.pair_protocol import (kitti_protocol_pairs, registrar_function, run_pair_protocol,
                                          summarise_pairs)
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar

VALIDATION = ((900, "urban"), (901, "suburban"), (902, "road"))  # the trainer's validation seeds


def validation_pairs(work: Path, frames: int) -> list[tuple[dict, object, list]]:
    """(clouds by frame, poses, pairs) per validation sequence, generating the sequences when missing."""
    out = []
    for k, (seed, style) in enumerate(VALIDATION):
        seq_dir = work / "sequences" / f"{k:02d}"
        if not (seq_dir / "times.txt").exists():
            generate_sequence(work, frames=frames, seed=seed, sequence=f"{k:02d}", sensor="hdl64", style=style)
        seq = KittiSequence(seq_dir)
        clouds, pairs = kitti_protocol_pairs(seq)
        out.append((clouds, seq.poses_lidar, pairs))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--work", default="results/validation", help="where the validation sequences are generated")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--refine", nargs="+", default=["none", "gicp"], choices=["none", "gicp"])
    args = ap.parse_args()
    data = validation_pairs(Path(args.work), args.frames)
    print(f"{sum(len(p) for _, _, p in data)} validation pairs (seeds {', '.join(str(s) for s, _ in VALIDATION)})")
    print("| checkpoint | refine | RR | RRE mean deg | RTE mean cm | RRE median | RTE median cm | ms/pair | failures |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path in args.checkpoints:
        plain = HD2RegRegistrar(Config().with_overrides({"hd2reg.checkpoint": path, "hd2reg.refine": "none"}))
        for refine in args.refine:
            config = Config().with_overrides({"hd2reg.checkpoint": path, "hd2reg.refine": refine})
            registrar = HD2RegRegistrar(config, model=plain.model, model_config=plain.model_config)
            rows = []
            for clouds, poses, pairs in data:
                rows += run_pair_protocol(registrar_function(registrar), clouds, poses, pairs, progress=True)[0]
            m = summarise_pairs(rows)
            cm = lambda v: "n/a" if v is None else f"{100 * v:.1f}"  # noqa: E731
            deg = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
            print(f"| {path} | {refine} | {m['rr']:.3f} ({m['pairs']}) | {deg(m['rre_deg_mean'])} | "
                  f"{cm(m['rte_m_mean'])} | {deg(m['rre_deg_median'])} | {cm(m['rte_m_median'])} | "
                  f"{m['mean_ms']:.0f} | {m['failures_reported']} |", flush=True)


if __name__ == "__main__":
    main()
