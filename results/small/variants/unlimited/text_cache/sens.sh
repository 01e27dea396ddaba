#!/bin/bash
# old code (76dc7e0), a cache that held the 64 longest instructions first: step 200 against rep_old's
cd /tmp
export MUJOCO_GL=egl PYTHONPATH=/tmp/wt_old
P=/work/main/.venv/bin/python
rm -rf /work/runs/es6k/cacheB /work/runs/es6k/rep_cacheB
$P - <<'PY'
import torch
torch.set_num_threads(1)
from lorel.text import TextEncoder
from lorel.reward.sampler import RewardData
from lorel.data.snapshot import Snapshot
d = RewardData(Snapshot("/work/runs/es/snap_base"), filter_do_nothing="auto")
longest = sorted(d.instructions, key=len)[-64:]
TextEncoder(cache_dir="/work/runs/es6k/cacheB").encode(longest)
print("cached", len(longest))
PY
$P -m lorel reward train --snapshot /work/runs/es/snap_base --out /work/runs/es6k/rep_cacheB --steps 3800 --eval-every 200 --lr 1e-3 --max-minutes 9  # stopped by hand after step 400 --threads 1 --seed 0 --cache-dir /work/runs/es6k/cacheB
