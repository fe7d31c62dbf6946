"""Minimal reproducer: XLA:CPU dies when a process runs out of memory mappings.

Every live compiled program keeps its machine code in memory mappings of its own, and a jit
cache keeps every program it compiled alive. The kernel allows a process
vm.max_map_count mappings (65530 by default); at the limit LLVM cannot map the next
program's code, logs "LLVM compilation error: Cannot allocate memory" and the process dies
(segfault or abort inside XLA): what killed the one-process test suite.

    python tests/xla_map_limit_repro.py                # fill to 2000 maps below the limit, then compile: dies
    python tests/xla_map_limit_repro.py --release 50   # the same, jax.clear_caches() + gc every 50: lives
    python tests/xla_map_limit_repro.py --headroom 0 --n 20000  # no filling: dies after thousands of compiles

Filling: one-page anonymous mappings with alternating protections (the kernel cannot merge
neighbours), so the limit is reached after a few dozen compiles instead of thousands.
"""

import argparse
import gc
import mmap
import time
from functools import partial

import jax
import jax.numpy as jnp


def n_maps() -> int:
    with open("/proc/self/maps", "rb") as f:
        return f.read().count(b"\n")


@partial(jax.jit, static_argnums=1)
def program(x, i):
    """A distinct compiled program for every static i, kept alive by jit's cache."""
    return jnp.sin(x * i) + jnp.cumsum(x) ** 2


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--headroom", type=int, default=2000, help="mappings left free after filling (0: no filling)")
    ap.add_argument("--n", type=int, default=2000, help="programs to compile")
    ap.add_argument("--release", type=int, default=0, help="jax.clear_caches() + gc.collect() every N programs")
    a = ap.parse_args()
    limit = int(open("/proc/sys/vm/max_map_count").read())
    x = jnp.ones(64)
    program(x, 0).block_until_ready()  # backend and its threads up before filling
    filler = []
    if a.headroom:
        while (need := limit - a.headroom - n_maps()) > 0:
            for k in range(len(filler), len(filler) + need):
                filler.append(mmap.mmap(-1, mmap.PAGESIZE, prot=mmap.PROT_READ | (mmap.PROT_WRITE * (k % 2))))
    client = jax.devices()[0].client
    print(f"vm.max_map_count={limit}  filler={len(filler)}  maps={n_maps()}", flush=True)
    t0 = time.time()
    for i in range(1, a.n + 1):
        program(x, i).block_until_ready()
        if a.release and i % a.release == 0:
            jax.clear_caches()
            gc.collect()
        if i % 10 == 0 or i == a.n:
            print(
                f"{i:6d} programs  maps={n_maps():6d}  live executables={len(client.live_executables()):5d}"
                f"  {time.time() - t0:6.1f} s",
                flush=True,
            )
    print("survived", flush=True)


if __name__ == "__main__":
    main()
