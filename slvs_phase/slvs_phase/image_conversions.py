"""sensor_msgs/Image <-> numpy without copies where the buffer allows.

Kept free of message imports: functions take and return plain attributes, so pure code
and tests can use them; nodes pass the message fields.
"""

import numpy as np

#: encodings SLVS reads and writes, with their dtype and channel count
ENCODINGS = {
    'mono8': (np.uint8, 1),
    'mono16': (np.uint16, 1),
    '32FC1': (np.float32, 1),
    '64FC1': (np.float64, 1),
}


def image_to_array(height, width, encoding, is_bigendian, step, data, accept=None):
    """View an Image's data as an array of shape (height, width).

    Parameters
    ----------
    height, width, encoding, is_bigendian, step, data
        The sensor_msgs/Image fields (`data` any buffer: bytes, array.array, memoryview).
    accept : iterable of str, optional
        Encodings the caller accepts (default: all of `ENCODINGS`).

    Raises
    ------
    ValueError
        Unknown or refused encoding, or data too short for height x step, or a row
        stride too small for the width.
    """
    accept = tuple(ENCODINGS) if accept is None else tuple(accept)
    if encoding not in accept:
        raise ValueError(f'image encoding {encoding!r} is not accepted here; '
                         f'expected one of {", ".join(accept)}')
    dtype, channels = ENCODINGS[encoding]
    dtype = np.dtype(dtype).newbyteorder('>' if is_bigendian else '<')
    row_bytes = width * channels * dtype.itemsize
    if height <= 0 or width <= 0:
        raise ValueError(f'image size {width} x {height} is empty')
    if step < row_bytes:
        raise ValueError(f'image step {step} B is smaller than a row of {width} '
                         f'{encoding} pixels ({row_bytes} B)')
    buf = memoryview(data).cast('B')
    if buf.nbytes < step * height:
        raise ValueError(f'image data is truncated: {buf.nbytes} B for {height} rows of '
                         f'{step} B ({height * step} B expected)')
    rows = np.frombuffer(buf, dtype=np.uint8, count=step * height).reshape(height, step)
    arr = rows[:, :row_bytes].view(dtype).reshape(height, width)
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder('='))
    return arr


def array_to_image_fields(array, encoding=None):
    """The Image fields (height, width, encoding, is_bigendian, step, data) for an array.

    `data` is a bytes-like view of a C-contiguous copy only when needed.
    """
    a = np.asarray(array)
    if a.ndim != 2:
        raise ValueError(f'expected a 2-D image array, got shape {a.shape}')
    if encoding is None:
        for enc, (dt, _) in ENCODINGS.items():
            if a.dtype == dt:
                encoding = enc
                break
        else:
            raise ValueError(f'no image encoding for dtype {a.dtype}')
    dtype, _ = ENCODINGS[encoding]
    a = np.ascontiguousarray(a, dtype=dtype)
    return {'height': a.shape[0], 'width': a.shape[1], 'encoding': encoding,
            'is_bigendian': 0, 'step': a.shape[1] * a.itemsize, 'data': a.tobytes()}
