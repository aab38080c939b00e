"""Images through OpenImageIO: 8-bit textures in, linear float EXR with alpha and PNG previews out.

Arrays are (H, W, C) float32, row 0 at the top of the image.
"""

from pathlib import Path

import numpy as np

from facecli.errors import InputError, LimitError, OutputError
from facecli.formats.atomic import atomic_path

MAX_TEXELS = 16384


def read_image(path, max_size=MAX_TEXELS, linear=False, rgb=False):
    """Read an image as (H, W, C) float32, integer formats scaled to [0, 1].

    Values as stored (8-bit sRGB stays encoded), or with `linear` in linear light: integer
    images (8/16-bit) are taken as sRGB-encoded and decoded, float images (EXR) as linear.
    With `rgb`, always (H, W, 3): grey (and grey + alpha) repeated, alpha dropped.
    Raises InputError when unreadable or not finite, LimitError when a side exceeds
    `max_size` texels.
    """
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: unreadable image ({_error(oiio) or 'unknown format'})")
    try:
        spec = inp.spec()
        if max(spec.width, spec.height) > max_size:
            raise LimitError(f"{path}: image {spec.width}x{spec.height} exceeds {max_size} texels "
                             "per side (raise it with --max-texels)")
        if spec.width <= 0 or spec.height <= 0 or spec.nchannels <= 0:
            raise InputError(f"{path}: empty image ({spec.width}x{spec.height}, "
                             f"{spec.nchannels} channels)")
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        problem = _error(inp) if pixels is None else ""
    except (RuntimeError, ValueError, TypeError) as e:  # OpenImageIO's Python errors
        raise InputError(f"{path}: unreadable image data ({e})") from None
    finally:
        inp.close()
    if pixels is None or pixels.size != spec.width * spec.height * spec.nchannels:
        raise InputError(f"{path}: unreadable image data{f' ({problem})' if problem else ''}")
    pixels = np.asarray(pixels, np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if not np.isfinite(pixels).all():
        raise InputError(f"{path}: the image has NaN or infinite values")
    colour = 1 if spec.nchannels < 3 else 3  # grey, grey + alpha; RGB, RGBA
    if linear and spec.format.basetype not in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE):
        pixels[:, :, :colour] = srgb_to_linear(pixels[:, :, :colour])
    if rgb:
        pixels = np.repeat(pixels[:, :, :1], 3, axis=2) if colour == 1 else pixels[:, :, :3]
    return pixels


def _error(obj):
    """OpenImageIO's last error message of `obj` (the module or an ImageInput/Output), one
    line; '' when there is none or it is not text."""
    try:
        return " ".join(obj.geterror().split())[:300]
    except (UnicodeDecodeError, AttributeError, RuntimeError):
        return "undecodable error message"


def srgb_to_linear(x):
    """sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1), same shape."""
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x):
    """Linear-light values to sRGB-encoded values in [0, 1], same shape."""
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


def write_image(path, pixels, metadata=None):
    """Write (H, W, C) float pixels, atomically: EXR as 32-bit float, else 8-bit (PNG).

    metadata: optional {name: str} stored as string attributes in the file's header.
    """
    import OpenImageIO as oiio

    pixels = np.ascontiguousarray(pixels, np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    h, w, c = pixels.shape
    exr = Path(path).suffix.lower() == ".exr"
    if not exr:
        pixels = np.round(np.clip(pixels, 0.0, 1.0) * 255.0).astype(np.uint8)
    spec = oiio.ImageSpec(w, h, c, oiio.FLOAT if exr else oiio.UINT8)
    if c == 4:
        spec.channelnames = ("R", "G", "B", "A")
        spec.alpha_channel = 3
    if exr:
        spec.attribute("compression", "zip")
        # a fixed date: the same pixels always give the same bytes (OpenEXR would stamp "now")
        spec.attribute("DateTime", "2000:01:01 00:00:00")
    for key, value in (metadata or {}).items():
        spec.attribute(key, str(value))
    else:
        spec.attribute("png:compressionLevel", 6)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise OutputError(f"{path}: cannot write image ({_error(oiio)})")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise OutputError(f"{path}: cannot write image ({_error(out)})")


def read_metadata(path, name):
    """The string attribute `name` of an image file's header, or None."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        return None
    try:
        value = inp.spec().getattribute(name)
    finally:
        inp.close()
    return value if isinstance(value, str) else None
