"""Format benchmark JSON files as the Markdown tables of the README.

    python -m experiments.report results/dynamics_benchmark_cpu.json [more.json ...]
"""

from __future__ import annotations

import json
import sys


def dynamics_table(doc: dict) -> str:
    lines = [f"**{doc['device']}** ({doc['platform']}), jax {doc['jax']}, mujoco {doc['mujoco']}, {doc['dtype']}, "
             f"robot {doc['robot']} (nv = {doc['nv']}); single unbatched bundle call: "
             f"{doc['single_call_us']:.0f} us with the robot as a jit argument, "
             f"{doc.get('single_call_closed_over_us', float('nan')):.0f} us with the robot closed over.", "",
             "| batch | bundle samples/s | mjx.forward samples/s | bundle / forward | bundle compile s | forward compile s"
             " | bundle output vs. memory-bandwidth bound |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        roof = f"{100 * r['roofline_fraction']:.2f} %" if "roofline_fraction" in r else "n/a"
        lines.append(f"| {r['batch']} | {r['bundle_samples_per_s']:.4g} | {r.get('forward_samples_per_s', float('nan')):.4g}"
                     f" | {r.get('ratio', float('nan')):.2f}x | {r['bundle_compile_s']:.1f} | "
                     f"{r.get('forward_compile_s', float('nan')):.1f} | {roof} |")
    if doc.get("estimation"):
        lines += ["", "Batched external-wrench estimation (six F/T sensors, four contacts):", "",
                  "| batch | samples/s | compile s |", "|---:|---:|---:|"]
        for r in doc["estimation"]:
            lines.append(f"| {r['batch']} | {r['samples_per_s']:.4g} | {r['compile_s']:.1f} |")
    return "\n".join(lines)


def main(argv=None):
    for path in (argv or sys.argv[1:]):
        print(dynamics_table(json.loads(open(path).read())))
        print()


if __name__ == "__main__":
    main()
