"""Where a compiled edge block's time goes: the kernel's own loop, and variants of it without a part.

    python docs/scripts/edge_block_variants.py [--edges 499025] [--nodes 15273] [--rounds 7]

Takes ``edge_range`` from ``vdgns/models/kernels.cpp`` as it is, makes variants of it by text
substitution (no edge product, no tanh, no stored latents, tiles of 1, 2, 4 or 8 edges
instead of the kernel's: 4 with AVX-512, 1 otherwise), compiles each with
``g++ -O3 -march=native`` into one program, and runs them alternately on random latents of the
120-trajectory rollout's shape (width 48, receivers sorted, senders within 40 nodes of their
receiver), one thread. Prints the best of ``--rounds`` per variant. Needs g++;
docs/benchmarks.md, "2026-12-17, the compiled CPU kernels" and "2026-12-18, an AVX2 CPU",
reports its numbers.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[2] / "vdgns" / "models" / "kernels.cpp"

#: variant name -> (text in the kernel, its replacement)
VARIANTS = {
    "kernel": None,
    "no product": (
        "for (int64_t k = 0; k < K; ++k) {\n      vf p[NV];",
        "for (int64_t k = 0; k < 0; ++k) {\n      vf p[NV];",
    ),
    "no tanh": ("const vf h = tanhv(acc[t][v]);", "const vf h = acc[t][v];"),
    "no store": ("if (kept != nullptr) save(kept + kW * v, h);", ""),
    "tiles of 1": ("constexpr int kTile = ", "constexpr int kTile = 1; // "),
    "tiles of 2": ("constexpr int kTile = ", "constexpr int kTile = 2; // "),
    "tiles of 4": ("constexpr int kTile = ", "constexpr int kTile = 4; // "),
    "tiles of 8": ("constexpr int kTile = ", "constexpr int kTile = 8; // "),
}

MAIN = r"""
#include <chrono>
#include <cstdio>
#include <random>
int main() {
  const int64_t N = %(nodes)d, E = %(edges)d, H = 48, K = 48;
  std::mt19937 g(0);
  std::uniform_real_distribution<float> U(-1, 1);
  std::vector<float> S(N * H), R(N * H), src(E * K), P(K * H), summed(N * H);
  for (auto& v : S) v = U(g);
  for (auto& v : R) v = U(g);
  for (auto& v : src) v = U(g);
  for (auto& v : P) v = 0.2f * U(g);
  std::vector<int64_t> snd(E), rec(E);
  for (int64_t e = 0; e < E; ++e) {
    rec[e] = e * N / E;
    snd[e] = std::min<int64_t>(N - 1, std::max<int64_t>(0, rec[e] + (int64_t)(40 * U(g))));
  }
  double best[%(count)d];
  for (int v = 0; v < %(count)d; ++v) best[v] = 1e30;
  for (int r = 0; r < %(rounds)d; ++r) {
%(calls)s
  }
%(prints)s
}
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--edges", type=int, default=499_025)
    p.add_argument("--nodes", type=int, default=15_273)
    p.add_argument("--rounds", type=int, default=7)
    args = p.parse_args()
    text = SOURCE.read_text()
    body = text[
        text.index("#if defined(__AVX512F__)") : text.index("template <int H16>\nvoid run_block")
    ]
    program = "#include <algorithm>\n#include <cstdint>\n#include <cstring>\n#include <vector>\n"
    calls, prints = [], []
    for v, (name, change) in enumerate(VARIANTS.items()):
        code = body
        if change is not None:
            if change[0] not in code:
                raise SystemExit(f"{SOURCE}: no {change[0]!r} to change for {name!r} any more")
            code = code.replace(change[0], change[1])
        program += f"namespace v{v} {{\n{code}\n}}\n"
        calls.append(
            f"    {{ std::fill(summed.begin(), summed.end(), 0.f);"
            f" v{v}::Block b{{S.data(), R.data(), src.data(), P.data(), nullptr, nullptr,"
            f" snd.data(), rec.data(), src.data(), summed.data(), K, K}};"
            f" auto t0 = std::chrono::steady_clock::now(); v{v}::edge_range<3>(b, 0, E);"
            f" best[{v}] = std::min(best[{v}], std::chrono::duration<double, std::milli>("
            f"std::chrono::steady_clock::now() - t0).count()); }}"
        )
        prints.append(
            f'  std::printf("%-11s %6.1f ms per block, %5.0f ns per edge\\n", "{name}",'
            f" best[{v}], best[{v}] * 1e6 / E);"
        )
    program += MAIN % {
        "nodes": args.nodes,
        "edges": args.edges,
        "count": len(VARIANTS),
        "rounds": args.rounds,
        "calls": "\n".join(calls),
        "prints": "\n".join(prints),
    }
    with tempfile.TemporaryDirectory() as tmp:
        cpp, exe = Path(tmp) / "variants.cpp", Path(tmp) / "variants"
        cpp.write_text(program)
        subprocess.run(["g++", "-O3", "-march=native", "-o", str(exe), str(cpp)], check=True)
        subprocess.run([str(exe)], check=True)


if __name__ == "__main__":
    main()
