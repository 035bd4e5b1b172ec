"""Copy a rollout dataset with every episode id prefixed, so that two builds' settings can be merged.

`insight train --data A --data B` refuses duplicate episode ids, and every build names its episodes
`<setting>-NNNNN`. The shipped default model is trained on the default build's settings and the
pi0fast-like build's shift setting, whose ids collide with the default build's:

    python docs/results/default_model/prefix_ids.py runs/bench-pi0fast/datasets/shift \
        runs/bench-pi0fast/datasets/pi0fast-like-shift --prefix pi0fast-like-
"""

from __future__ import annotations

import argparse
import dataclasses

from insight_core.research.dataset_writer import DatasetWriter
from insight_core.research.datasets import read_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", help="dataset folder to read")
    p.add_argument("out", help="new dataset folder to write")
    p.add_argument("--prefix", required=True, help="prepended to every episode id")
    args = p.parse_args()
    ds = read_dataset(args.source)
    meta = {**ds.metadata, "copied_from": args.source, "episode_id_prefix": args.prefix}
    with DatasetWriter(args.out, ds.contract, meta) as writer:
        for ep in ds.episodes:
            writer.write(dataclasses.replace(ep, episode_id=args.prefix + ep.episode_id))
    print(f"wrote {len(ds.episodes)} episodes to {args.out}")


if __name__ == "__main__":
    main()
