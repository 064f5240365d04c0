#!/usr/bin/env bash
# Copy a leaderboard output's light files and each finished run's best.pt (no last.pt, sample plots or
# event files) into this folder, so that a sweep spanning several sittings keeps its finished runs in git
# and `predzoo leaderboard --rescore` can score them again. With --unfinished, the runs still training
# also keep best.pt and last.pt, so the next sitting continues them where they were (for the last copy
# of a sitting, once the sweep is stopped).
# DEST (default: this folder) is where the copy goes, for a sweep in progress beside a finished one.
#   bash results/leaderboard/sync.sh /work/lb-converged [--unfinished] [DEST]
set -euo pipefail
src=${1:?usage: sync.sh LEADERBOARD_OUT [--unfinished|--finished] [DEST]}
unfinished=${2:-}
if [ -n "${3:-}" ]; then mkdir -p "$3"; dst=$(cd "$3" && pwd); else dst=$(cd "$(dirname "$0")" && pwd); fi
cd "$src"
cp runs.json registry.toml "$dst"/
for run in runs/*/; do
    if [ ! -f "$run/metrics.json" ] && [ "$unfinished" != "--unfinished" ]; then continue; fi
    mkdir -p "$dst/$run"
    for f in metrics.json status.json spec.json run.json log.jsonl per_target.npz worker.log; do
        if [ -f "$run$f" ]; then cp "$run$f" "$dst/$run"; fi
    done
    case "$run" in runs/gat2-*-seed0-*) if [ -f "$run/curves.png" ]; then cp "$run/curves.png" "$dst/$run"; fi ;; esac
    if [ -f "$run/metrics.json" ]; then
        rm -f "$dst/$run/last.pt"
        cp "$run/best.pt" "$dst/$run"
    else  # last.pt first: the trainer writes best.pt before last.pt, so this best.pt is never older
        for f in last.pt best.pt; do if [ -f "$run$f" ]; then cp "$run$f" "$dst/$run"; fi; done
    fi
done
