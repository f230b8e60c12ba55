#!/usr/bin/env bash
# light.sh RUN_DIR NAME: the run directory without its checkpoints (config, metrics, summary,
# export.npz: a few MB) as $OUT/NAME.tar, for evaluate / analyze on another machine.
tar cf "$OUT/$2.tar" --exclude=checkpoints -C "$1" .
