"""The machine and commit a measurement ran on, for the records that eval/headline.sh and
eval/perf/peers.sh write."""
import os
import platform
import subprocess


def lscpu():
    """lscpu's fields as a dict."""
    info = {}
    for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
        k, _, v = line.partition(":")
        info[k.strip()] = v.strip()
    return info


def machine():
    """CPU model, family, cores, memory and the instruction sets the kernels pick between."""
    cpu = lscpu()
    flags = cpu.get("Flags", "").split()
    mem_kb = next(int(l.split()[1]) for l in open("/proc/meminfo") if l.startswith("MemTotal"))
    return {"cpu": cpu.get("Model name"), "cpu_family": cpu.get("CPU family"),
            "cpu_model": cpu.get("Model"), "cores": os.cpu_count(),
            "memory_gib": round(mem_kb / 2**20, 1), "arch": platform.machine(),
            "avx512f": "avx512f" in flags, "amx_tile": "amx_tile" in flags}


def commit():
    """The checked-out commit (the working tree may differ: the record says so where it did)."""
    return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
