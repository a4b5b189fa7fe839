"""LZF decompression (the codec of PCD's ``binary_compressed`` payloads), in pure Python."""

__all__ = ["lzf_decompress"]


def lzf_decompress(data, expected_size):
    """Decompress an LZF stream.

    Parameters
    ----------
    data : bytes
    expected_size : int
        Size of the decompressed data, as the container records it.

    Returns
    -------
    bytes

    Raises
    ------
    ValueError
        When the stream is corrupt or truncated, or decodes to another size.
    """
    src = memoryview(bytes(data))
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n:
                raise ValueError("LZF literal run goes past the end of the data (truncated)")
            out += src[i:i + length]
            i += length
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF back-reference is truncated")
            length += src[i]
            i += 1
        if i >= n:
            raise ValueError("LZF back-reference is truncated")
        offset = ((ctrl & 0x1F) << 8) + src[i] + 1
        i += 1
        length += 2
        start = len(out) - offset
        if start < 0:
            raise ValueError("LZF back-reference points before the start of the data")
        if offset >= length:
            out += out[start:start + length]
        else:  # overlapping copy: the pattern of `offset` bytes repeats
            pattern = out[start:]
            reps, rest = divmod(length, offset)
            out += pattern * reps + pattern[:rest]
        if len(out) > expected_size:
            break
    if len(out) != expected_size:
        raise ValueError(f"LZF data decodes to {len(out)} bytes, expected {expected_size}")
    return bytes(out)
