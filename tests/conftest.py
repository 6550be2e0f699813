import os

# Tests run on the CPU in float32, the same as CI; keep XLA from grabbing every core twice over.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
