"""Kernels in the body of the main while loop of dumped, optimised HLO modules: one JSON line each.

    XLA_FLAGS="--xla_dump_to=/tmp/hlo --xla_dump_hlo_as_text" python benchmarks/update_cost.py ...
    python benchmarks/hlo_kernels.py /tmp/hlo/module_*.jit_loop.*after_optimizations.txt

Counts the instructions of the loop body that launch work on a GPU (fusions by kind, custom
calls by target, any other op left unfused), not parameters, tuples, constants or bitcasts. For
`update_cost.py`'s loops this is the kernels per update (session 52: `fixed_batch` 33 on an
H200; session 53 on an H100: 33 / 30 / 31 / 27 / 29 for fixed_batch, no_loss, flat_params,
folded_bias, flat_folded).
"""

import collections
import json
import re
import sys

FREE = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")


def loop_body_kernels(text: str) -> collections.Counter:
    entry = text.split("\nENTRY", 1)[1]
    body = re.search(r"body=(%[\w.\-]+)", entry).group(1)
    block = re.search(r"^" + re.escape(body) + r" .*?\{\n(.*?)^\}", text, re.S | re.M).group(1)
    ops = collections.Counter()
    for line in block.splitlines():
        match = re.match(r"\s*(?:ROOT )?%[\w.\-]+ = .*? ([a-z\-]+)\(", line)
        if not match or match.group(1) in FREE:
            continue
        op = match.group(1)
        detail = re.search(r'custom_call_target="([^"]+)"|kind=(k\w+)', line)
        if op in ("custom-call", "fusion") and detail:
            op += ":" + (detail.group(1) or detail.group(2))
        ops[op] += 1
    return ops


if __name__ == "__main__":
    for path in sys.argv[1:]:
        ops = loop_body_kernels(open(path).read())
        print(json.dumps({"benchmark": "hlo_kernels", "file": path, "kernels": sum(ops.values()), "ops": dict(ops)}))
