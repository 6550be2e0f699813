# A tiny setup that runs every stage in minutes (CI smoke test): few bodies, short clips, few epochs.
name: quick
seed: 0
body: default
