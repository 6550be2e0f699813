"""The suite's child processes: python -m jsoft.bench external MODULE KWARGS_JSON TARGET (the suite
itself: python -m experiments.run bench)."""
import json
import sys

from jsoft.bench.external import call_external
from jsoft.files import to_jsonable

if len(sys.argv) == 5 and sys.argv[1] == "external":
    result = call_external(sys.argv[2], json.loads(sys.argv[3]), float(sys.argv[4]),
                           progress=lambda msg: print(msg, file=sys.stderr))
    print(json.dumps(to_jsonable(result, default=repr)))
else:
    print("usage: python -m jsoft.bench external MODULE KWARGS_JSON TARGET", file=sys.stderr)
    sys.exit(2)
