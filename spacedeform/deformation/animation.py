"""Cage animations: the poses of a cage over frames, and geometry deformed frame by frame.

Implementation notes: ``docs/guide/implementation.md``.
"""
import glob
import os
import re
import time as clock

from ..geometry.volume import Volume
from ..io import read, write
from ..io.usd import (USD_EXTENSIONS, AnimationWriter, VolumeAnimationWriter, animated_points, prim_of,
                      stage_metadata)
from ..io.usd import volume_files as usd_volume_files
from ..mesh.cage import Cage, CageError, posed_positions
from .binding import Binding, bind
from .volume import deform_volume

__all__ = ["FramePattern", "FrameRecord", "animate", "frame_number", "parse_frames", "pose_files", "read_poses"]

_HASHES = re.compile(r"#+")
_PRINTF = re.compile(r"%(0?)(\d*)d")


def _is_usd(path):
    return os.path.splitext(os.fspath(path))[1].lower() in USD_EXTENSIONS


class FramePattern:
    """A file name with a frame number in it: ``out_####.ply`` (zero-padded to the number of ``#``) or
    ``out_%04d.ply`` (printf style), one frame number field in the name (not in the folder).

    Raises ValueError for a name without such a field, or with several.
    """

    def __init__(self, text):
        self.text = os.fspath(text)
        folder, name = os.path.split(self.text)
        fields = [(m, "#") for m in _HASHES.finditer(name)] + [(m, "%") for m in _PRINTF.finditer(name)]
        if len(fields) != 1:
            raise ValueError(f"{self.text!r}: a frame pattern has one frame number field (#### or %04d) in its "
                             f"file name, this one has {len(fields)}")
        match, style = fields[0]
        self.folder, self.prefix, self.suffix = folder, name[:match.start()], name[match.end():]
        self.width = len(match.group()) if style == "#" else int(match.group(2) or 0)
        self._regex = re.compile(re.escape(self.prefix) + r"(-?\d+)" + re.escape(self.suffix) + r"\Z")

    @staticmethod
    def is_pattern(text):
        """Whether ``text``'s file name holds a frame number field."""
        name = os.path.basename(os.fspath(text))
        return bool(_HASHES.search(name) or _PRINTF.search(name))

    def path(self, frame):
        """The file of frame ``frame`` (an int)."""
        sign = "-" if frame < 0 else ""
        return os.path.join(self.folder, f"{self.prefix}{sign}{abs(int(frame)):0{self.width}d}{self.suffix}")

    def existing(self):
        """``{frame: path}`` of the files that match the pattern."""
        found = {}
        if not os.path.isdir(self.folder or "."):
            return found
        for name in sorted(os.listdir(self.folder or ".")):
            match = self._regex.match(name)
            if match and (self.width == 0 or len(match.group(1).lstrip("-")) >= self.width):
                found.setdefault(int(match.group(1)), os.path.join(self.folder, name))
        return found


def pose_files(source):
    """``[(frame, path)]`` in frame order of a file pattern or a glob; ValueError when nothing matches, or
    when a glob's file has no number or two share one."""
    source = os.fspath(source)
    if FramePattern.is_pattern(source):
        files = sorted(FramePattern(source).existing().items())
    elif glob.has_magic(source):
        files = {}
        for path in sorted(glob.glob(source)):
            numbers = re.findall(r"\d+", os.path.basename(path))
            if not numbers:
                raise ValueError(f"{path}: matched by {source!r} but has no frame number in its name")
            frame = int(numbers[-1])
            if frame in files:
                raise ValueError(f"{files[frame]} and {path} both have frame number {frame}")
            files[frame] = path
        files = sorted(files.items())
    else:
        raise ValueError(f"{source!r} is not a frame pattern (cage_####.obj, cage_%04d.ply), a glob or a USD file")
    if not files:
        raise ValueError(f"no file matches {source!r}")
    return files


def read_poses(source, *, prim=None):
    """The poses of an animated cage: yields ``(time, vertices)``, ``vertices`` ``(V, 3)`` float64.

    Parameters
    ----------
    source : str or os.PathLike
        A file pattern (``cage_####.obj``, ``cage_%04d.ply``) or a glob, one cage file per frame (the
        time is the frame number), or a USD file (``.usd``, ``.usda``, ``.usdc``) whose mesh prim has time
        samples (its points' and its transforms'; world-space points; a prim without samples is one pose
        at the stage's start time code).
    prim : str, optional
        USD: the mesh prim's path, when the stage holds several.

    Raises
    ------
    ValueError
        No file matches the pattern; ``prim`` given for files that are not USD.
    GeometryFileError
        A pose file that cannot be read.
    """
    if _is_usd(source):
        times, points_at = animated_points(source, prim=prim)
        for time in times:
            yield time, points_at(time)
        return
    if prim is not None:
        raise ValueError(f"{os.fspath(source)}: prim= applies to USD pose files only")
    for frame, path in pose_files(source):
        yield frame, read(path, kind="mesh").vertices


def frame_number(time):
    """The integer frame of a pose's ``time`` (ValueError for a time code between frames)."""
    if time is None or float(time) != round(float(time)):
        raise ValueError(f"time code {time} is not a whole frame: a frame pattern output needs whole frames "
                         f"(write a .usd output for sub-frame times)")
    return int(round(float(time)))


def parse_frames(text):
    """The frame selection of ``--frames``: ``"10-50"``, ``"7"``, ``"1,5,10-20"`` (inclusive ranges of
    time codes); returns a function of a time giving whether it is selected. ValueError for bad text."""
    ranges = []
    for part in str(text).split(","):
        match = re.fullmatch(r"\s*(-?\d+(?:\.\d*)?)\s*(?:-\s*(-?\d+(?:\.\d*)?)\s*)?", part)
        if not match:
            raise ValueError(f"--frames {text!r}: each part is a frame (7) or a range (10-50), not {part!r}")
        lo = float(match.group(1))
        hi = float(match.group(2)) if match.group(2) is not None else lo
        if hi < lo:
            raise ValueError(f"--frames {text!r}: the range {part.strip()!r} ends before it starts")
        ranges.append((lo, hi))
    return lambda time: any(lo <= float(time) <= hi for lo, hi in ranges)


class FrameRecord:
    """What :func:`animate` did at one frame: ``time``, ``path`` (the file written, or the USD output),
    ``seconds`` (deformation and write), ``skipped`` (already written, ``resume``) and ``report`` (a
    volume's :class:`~spacedeform.deformation.volume.GridReport` list, else None)."""

    def __init__(self, time, path, seconds, skipped=False, report=None):
        self.time, self.path, self.seconds, self.skipped, self.report = time, path, seconds, skipped, report

    def __repr__(self):
        return f"FrameRecord(time={self.time}, path={self.path!r}, seconds={self.seconds:.3f}, skipped={self.skipped})"


def _volume_sequence(source, prim):
    """``{frame: path}`` of a VDB sequence: a pattern of .vdb files, or a USD volume with a time-sampled
    ``filePath`` (one file per time); None for a single volume."""
    if _is_usd(source):
        if prim_of(source, prim=prim)[1] != "volume":
            return None
        entries = usd_volume_files(source, prim=prim)
        if len(entries) == 1 and entries[0][0] is None:
            return None
        sequence = {}
        for time, files in entries:
            if len(files) != 1:
                raise ValueError(f"{source}: at time {time} the volume's fields name {len(files)} files; a VDB "
                                 f"sequence has one file per frame")
            sequence[time] = next(iter(files))
        return sequence
    if FramePattern.is_pattern(source):
        if os.path.splitext(source)[1].lower() != ".vdb":
            raise ValueError(f"{source!r}: an input sequence is a VDB sequence (smoke_####.vdb); other geometry "
                             f"is one file, deformed by every pose")
        return dict(pose_files(source))
    return None


def animate(input, output, poses, *, cage=None, binding=None, prim=None, input_prim=None, method="mvc",
            frames=None, resume=False, dtype="float32", device=None, progress=True, vectors=(), distortion=False,
            grids=None, preserve_mass=False, volume_files=None, **options):
    """Deform ``input`` by every pose of ``poses`` and write the frames: a generator of :class:`FrameRecord`.

    Parameters
    ----------
    input : str
        Geometry file (point cloud, mesh, soup, .vdb volume, USD), or a VDB sequence (``smoke_####.vdb``,
        or a USD volume with a time-sampled ``filePath``), whose frames pair with the poses' by number.
    output : str
        A frame pattern (``out_####.ply``, ``fog_%04d.vdb``: one file per frame, numbered by the pose's
        frame) or a ``.usd``/``.usda``/``.usdc`` file (one prim with a time sample per frame; for a volume,
        a ``UsdVolVolume`` whose fields name the frame's .vdb file, written by ``volume_files``).
    poses : str
        Pose source of :func:`read_poses`.
    cage : str or Cage, optional
        The rest cage (a USD file's mesh prim ``prim`` at its earliest time, when the cage is USD).
    binding : str or Binding, optional
        Instead of ``cage``: a binding made for ``input`` (not for volumes).
    prim : str, optional
        The poses' (and a USD rest cage's) mesh prim.
    input_prim : str, optional
        The input's prim, when it is a USD stage with several.
    method, dtype, device, progress, vectors, distortion, grids, preserve_mass, **options
        As for :func:`spacedeform.bind` / :func:`spacedeform.deform`; ``progress`` is for the bind and the
        volume stages (the frames are reported by the records).
    frames : str, optional
        ``--frames`` selection (:func:`parse_frames`).
    resume : bool
        Skip frames already written: pattern outputs whose file exists, USD output time samples (the
        existing file's frames are kept, the others added; a volume's: its .vdb files that exist).
    volume_files : str, optional
        A volume into a USD output: the frame pattern of its .vdb files (default: the USD file's name with
        ``_####.vdb``, beside it).

    Yields
    ------
    FrameRecord
        One per selected frame, in pose order.
    """
    if (cage is None) == (binding is None):
        raise ValueError("give the rest cage or a binding (one of them)")
    selected = parse_frames(frames) if frames is not None else (lambda time: True)
    usd_output = _is_usd(output)
    if not usd_output and not FramePattern.is_pattern(output):
        raise ValueError(f"{output!r}: the output is a frame pattern (out_####.ply) or a USD file")
    pattern = None if usd_output else FramePattern(output)
    sequence = None if binding is not None else _volume_sequence(os.fspath(input), input_prim)
    chosen = [(time, vertices) for time, vertices in read_poses(poses, prim=prim) if selected(time)]
    if not chosen:
        raise ValueError(f"no pose of {poses} is in the frames selected ({frames})")
    if pattern is not None:
        for time, _ in chosen:
            frame_number(time)
    if sequence is not None:
        missing = [time for time, _ in chosen if time not in sequence]
        if missing:
            raise ValueError(f"{input}: the volume sequence has no frame for poses {missing[:10]}"
                             f"{' ...' if len(missing) > 10 else ''}")
    engine = dict(dtype=dtype, device=device, progress=progress)
    if binding is not None:
        bound = binding if isinstance(binding, Binding) else Binding.load(binding)
        geometry = read(input, **({} if input_prim is None else {"prim": input_prim}))
        if isinstance(geometry, Volume):
            raise ValueError(f"{input} is a volume: volumes are deformed by inverse mapping (--cage), not a binding")
        bound.attach(geometry)
        rest = bound.cage
    else:
        rest = cage if isinstance(cage, Cage) else Cage.load(
            cage, **({"prim": prim} if prim is not None and _is_usd(cage) else {}))
        geometry = None if sequence is not None else read(input, **({} if input_prim is None else {"prim": input_prim}))
    for time, vertices in chosen:     # a pose of another vertex count is refused before any work
        try:
            posed_positions(rest, vertices)
        except CageError as error:
            raise CageError(f"{poses}, the pose at time {time:g}: {error}") from None
    volume = sequence is not None or isinstance(geometry, Volume)
    if volume_files is not None and not (volume and usd_output):
        raise ValueError("volume_files applies to a volume written to a USD output only")

    done, writer = set(), None
    if volume and usd_output:
        pattern = FramePattern(volume_files if volume_files is not None
                               else os.path.splitext(os.fspath(output))[0] + "_####.vdb")
        writer = VolumeAnimationWriter(output, metadata=_output_metadata(input, poses),
                                       prim=_volume_prim(input, input_prim))
        if resume:
            done = {float(frame) for frame in pattern.existing()}
            if os.path.exists(output):    # frames of an earlier run kept
                for time, files in usd_volume_files(output):
                    if time is not None and len(files) == 1:
                        writer.add(next(iter(files)), time)
    elif usd_output:
        writer = AnimationWriter(output, metadata=_output_metadata(input, poses))
        if resume and os.path.exists(output):
            times, _ = animated_points(output)
            for time in times:
                writer.add(read(output, time=time), time)
                done.add(float(time))
    elif resume:
        done = {float(frame) for frame in pattern.existing()}

    if pattern is not None and pattern.folder:
        os.makedirs(pattern.folder, exist_ok=True)
    if volume:
        yield from _volume_frames(geometry, sequence, rest, chosen, done, pattern, writer, method, engine,
                                  dict(options, grids=grids, preserve_mass=preserve_mass))
        return
    todo = [(time, vertices) for time, vertices in chosen if float(time) not in done]
    if binding is None and todo:
        bound = bind(geometry, rest, method, source=os.fspath(input), **engine, **options)
    moved_frames = bound.apply_sequence(todo, vectors=vectors, distortion=distortion) if todo else iter(())
    for time, _ in chosen:
        path = output if usd_output else pattern.path(frame_number(time))
        if float(time) in done:
            yield FrameRecord(time, path, 0.0, skipped=True)
            continue
        start = clock.perf_counter()
        moved = next(moved_frames)
        if writer is not None:
            writer.add(moved, time)
        else:
            write(path, moved)
        yield FrameRecord(time, path, clock.perf_counter() - start)
    if writer is not None:
        writer.close()


def _output_metadata(input, poses):
    """The stage metadata a USD output keeps: the poses' stage's (times) over the input's (units, up axis); none
    (the frames' range, USD's defaults) when neither is USD."""
    metadata = {}
    if _is_usd(input):
        metadata.update(stage_metadata(input))
    if _is_usd(poses):
        found = stage_metadata(poses)
        if not _is_usd(input):
            metadata.update(found)
        else:
            metadata.update({key: found[key] for key in ("timeCodesPerSecond", "framesPerSecond", "startTimeCode",
                                                         "endTimeCode") if key in found})
    return metadata


def _volume_prim(input, input_prim):
    """The volume prim of a USD output: the input's, when it is a USD volume."""
    if _is_usd(input):
        path, kind = prim_of(input, prim=input_prim)
        if kind == "volume":
            return path
    return None


def _volume_frames(volume, sequence, rest, chosen, done, pattern, writer, method, engine, options):
    """The frames of a volume (or VDB sequence): inverse mapping per pose, the rest-side work of each grid
    done once (for a sequence, once per frame's grids); each frame's .vdb file named in ``writer`` (a
    :class:`~spacedeform.io.usd.VolumeAnimationWriter`, or None)."""
    rest_work = {}
    for time, vertices in chosen:
        path = pattern.path(frame_number(time))
        if float(time) in done:
            if writer is not None:
                writer.add(path, time)
            yield FrameRecord(time, path, 0.0, skipped=True)
            continue
        start = clock.perf_counter()
        frame = volume if sequence is None else read(sequence[time])
        result = deform_volume(frame, rest, vertices, method, rest_work=rest_work, **engine, **options)
        write(path, result)
        if writer is not None:
            writer.add(path, time)
        yield FrameRecord(time, path, clock.perf_counter() - start, report=result.report)
    if writer is not None:
        writer.close()
