#!/usr/bin/env bash
# One prepared GPU check (issue 12): on a machine with a CUDA GPU, BEVerse-Tiny frames per second streamed (the
# studio's per-keyframe forward: 6 new images, past BEVs cached) and recomputed (all 18 images), next to the
# paper's 4.4 FPS for BEVerse-Tiny (its efficiency table; the GPU it was timed on is not named there). Random
# weights: speed does not depend on the weight values. Usage: bash bench/gpu_check.sh [extra `beverse bench e2e` flags]
# Needs a torch build with CUDA in the environment it runs in (the project's lock installs the CPU build).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'error: no CUDA device visible to torch ' + torch.__version__)"
"$PY" -c "import torch; print('GPU:', torch.cuda.get_device_name(0), '| torch', torch.__version__)"
out=$(mktemp)
"$PY" -m beverse bench e2e --config tiny --device cuda --reps 10 --warmup 3 --json "$@" > "$out"
"$PY" - "$out" <<'PYEOF'
import json, sys
r = json.load(open(sys.argv[1]))["results"][0]
stream, full = r["streaming_s"]["median"], r["recompute_all_s"]["median"]
print(f"BEVerse-Tiny on {r['device']}: streamed {1 / stream:.2f} frames/s ({stream * 1000:.1f} ms), "
      f"recomputed {1 / full:.2f} frames/s ({full * 1000:.1f} ms); paper: 4.4 FPS")
PYEOF
rm -f "$out"
