"""Progress bars for long work: tqdm, shown only on a terminal, and off on request."""
from contextlib import contextmanager


@contextmanager
def progress_bar(total, description, enabled=True):
    """A tqdm bar of ``total`` items; ``enabled=False`` (or no terminal) shows nothing."""
    from tqdm import tqdm  # 0.03 s (its version lookup): not imported with spacedeform

    bar = tqdm(total=total, desc=description, unit="pt", unit_scale=True, leave=False,
               disable=None if enabled else True)
    try:
        yield bar
    finally:
        bar.close()
