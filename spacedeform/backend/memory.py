"""The memory budget, checked before an operation allocates in proportion to its parameters.

Implementation notes: ``docs/guide/implementation.md``.
"""
import os
import re

__all__ = ["ENVIRONMENT_VARIABLE", "ResourceError", "available_memory", "check_memory", "format_bytes",
           "memory_budget", "parse_size", "shares_host_memory"]

ENVIRONMENT_VARIABLE = "SPACEDEFORM_MEMORY_LIMIT"
_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([KMGT]?)(?:I?B)?\s*$", re.IGNORECASE)


class ResourceError(MemoryError):
    """An operation refused before it starts: its estimated peak memory exceeds the budget.

    Attributes
    ----------
    needed, available : int
        The estimate and the budget, in bytes.
    """

    def __init__(self, what, needed, available, source, advice):
        self.needed, self.available = int(needed), int(available)
        super().__init__(f"{what} needs about {format_bytes(needed)} of memory, {source} is "
                         f"{format_bytes(available)}: {advice}")


def parse_size(text):
    """Bytes in ``text``: ``"2000000000"``, ``"512M"``, ``"8G"``, ``"1.5GiB"`` (K, M, G, T: powers of 1024)."""
    match = _SIZE.match(str(text))
    if not match:
        raise ValueError(f"{text!r} is not a memory size: give bytes, or a number with K, M, G or T (e.g. 8G)")
    return int(float(match.group(1)) * _UNITS[match.group(2).upper()])


def format_bytes(count):
    """``count`` bytes as text: ``"6.3 GiB"``, ``"512 MiB"``, ``"900 B"``."""
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if count >= size:
            return f"{count / size:.3g} {unit}"
    return f"{int(count)} B"


def available_memory():
    """Bytes of memory available to a new allocation: ``MemAvailable`` (Linux), else the physical memory."""
    try:
        with open("/proc/meminfo") as info:
            for line in info:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def memory_budget():
    """``(bytes, what they are)``: the memory available, or the ``SPACEDEFORM_MEMORY_LIMIT`` when lower."""
    available = available_memory()
    setting = os.environ.get(ENVIRONMENT_VARIABLE, "").strip()
    if setting:
        try:
            limit = parse_size(setting)
        except ValueError as error:
            raise ValueError(f"{ENVIRONMENT_VARIABLE}: {error}") from None
        if limit < available:
            return limit, f"the memory limit ({ENVIRONMENT_VARIABLE} or --memory-limit)"
    return available, "the memory available"


def check_memory(nbytes, what, advice):
    """Raise :class:`ResourceError` when ``nbytes`` (an operation's estimated peak) exceeds the budget.

    Parameters
    ----------
    nbytes : int
    what : str
        The operation, e.g. ``"harmonic coordinates at resolution 512 (1.4e8 grid nodes)"``.
    advice : str
        What to change, e.g. ``"use a lower resolution"``.
    """
    budget, source = memory_budget()
    if nbytes > budget:
        raise ResourceError(what, nbytes, budget, source, advice)


def shares_host_memory(engine):
    """Whether buffers of ``engine`` (an Engine, or ``"numpy"``) take host memory: the NumPy twin and
    CPU devices (PoCL) do, GPUs have their own."""
    if isinstance(engine, str):
        return True
    import pyopencl as cl

    return bool(engine.device.type & cl.device_type.CPU)
