"""Running native libraries that talk to the process's file descriptors: TetGen and fTetWild print
to standard output from C++ and write files into the working directory; CHOLMOD prints its warnings
to standard error before the Python error that says the same."""
import contextlib
import os
import tempfile


@contextlib.contextmanager
def native_output_silenced():
    """Standard output and error sent to /dev/null and the working directory a temporary one (removed
    after) for the duration; Python's own exceptions pass as usual."""
    saved_directory = os.getcwd()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryDirectory(prefix="spacedeform-native-") as scratch, open(os.devnull, "w") as null:
        try:
            os.chdir(scratch)
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for descriptor in saved:
                os.close(descriptor)
            os.chdir(saved_directory)
