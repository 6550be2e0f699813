# The embedded default run: CC0 body, simulated 4D data from the CMU clips, every stage.
name: default
seed: 0
body: default
