"""Images through OpenImageIO: 8-bit textures in, linear float EXR with alpha and PNG previews out.

Arrays are (H, W, C) float32, row 0 at the top of the image.
"""

import os
from pathlib import Path

import numpy as np

from facecli.errors import InputError, LimitError, OutputError
from facecli.formats.atomic import atomic_path
from facecli.hints import option_hint
from facecli.limits import MAX_TEXELS  # noqa: F401  (the readers' default)

CHUNK_VALUES = 1 << 24  # values decoded at a time: memory beyond the output stays ~64 MB


def oiio_name(path, error=InputError):
    """`path` as OpenImageIO takes it: the file system's bytes of the name, as UTF-8 text
    (whatever the process's locale: Python's C/POSIX locale may decode names as ASCII)."""
    try:
        return os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{path}: the file name is not UTF-8, which OpenImageIO needs") from None


def _open(path):
    """An OpenImageIO ImageInput on `path`, colours unassociated (as stored: OIIO would
    otherwise premultiply them by alpha). Raises InputError naming the file."""
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(oiio_name(path), config)
    if inp is None:
        raise InputError(f"{path}: unreadable image ({_error(oiio) or 'unknown format'})")
    return inp


def image_size(path):
    """(width, height) in texels of an image file, from its header. Raises InputError when the
    file is missing or not an image."""
    inp = _open(path)
    try:
        spec = inp.spec()
        return spec.width, spec.height
    finally:
        inp.close()


def read_image(path, max_size=MAX_TEXELS, linear=False, rgb=False):
    """Read an image as (H, W, C) float32, integer formats scaled to [0, 1].

    Values as stored (8-bit sRGB stays encoded), or with `linear` in linear light: integer
    images (8/16-bit) are taken as sRGB-encoded and decoded, float images (EXR) as linear.
    Colour is read as stored, never premultiplied by an alpha channel. With `rgb`, always
    (H, W, 3): grey (and grey + alpha) repeated, alpha dropped (it is no part of the colour).
    Decoded a band of rows at a time: memory beyond the result stays small. Raises InputError
    when unreadable or not finite, LimitError when a side exceeds `max_size` texels.
    """
    return _decode(path, max_size, linear, rgb, keep=True)


def check_image(path, max_size=MAX_TEXELS):
    """Decode an image completely without keeping it (a band of rows at a time), raising
    what read_image would. Returns (width, height)."""
    return _decode(path, max_size, False, False, keep=False)


def _decode(path, max_size, linear, rgb, keep):
    import OpenImageIO as oiio

    path = Path(path)
    inp = _open(path)
    try:
        spec = inp.spec()
        w, h, nch = spec.width, spec.height, spec.nchannels
        if max(w, h) > max_size:
            raise LimitError(f"{path}: image {w}x{h} exceeds {max_size} texels "
                             f"per side (raise it with {option_hint('--max-texels N')})")
        if w <= 0 or h <= 0 or nch <= 0:
            raise InputError(f"{path}: empty image ({w}x{h}, {nch} channels)")
        colour = 1 if nch < 3 else 3  # grey, grey + alpha; RGB, RGBA
        read = colour if rgb else nch  # channels decoded
        decode = linear and spec.format.basetype not in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
        # 8-bit sRGB is decoded through a table of its 256 values (the same floats)
        table = _srgb_table(oiio) if keep and decode and spec.format.basetype == oiio.UINT8 else None
        out = np.empty((h, w, 3 if rgb else nch), np.float32) if keep else None
        step = max(1, CHUNK_VALUES // (w * read))
        for y0 in range(0, h, step):
            y1 = min(h, y0 + step)
            band = inp.read_scanlines(0, 0, y0, y1, 0, 0, read,
                                      oiio.FLOAT if table is None else oiio.UINT8)
            if band is None or np.size(band) != (y1 - y0) * w * read:
                problem = _error(inp)
                raise InputError(f"{path}: unreadable image data{f' ({problem})' if problem else ''}")
            if table is not None:
                codes = np.asarray(band).reshape(y1 - y0, w, read)
                out[y0:y1, :, :colour if not rgb else 3] = table[1][codes[:, :, :colour]]
                if not rgb:
                    out[y0:y1, :, colour:] = table[0][codes[:, :, colour:]]
                continue
            band = np.asarray(band, np.float32).reshape(y1 - y0, w, read)
            if not np.isfinite(band).all():
                raise InputError(f"{path}: the image has NaN or infinite values")
            if not keep:
                continue
            if decode:
                band[:, :, :colour] = srgb_to_linear(band[:, :, :colour])
            out[y0:y1] = band if not (rgb and colour == 1) else band[:, :, :1]
    except (RuntimeError, ValueError, TypeError) as e:  # OpenImageIO's Python errors
        raise InputError(f"{path}: unreadable image data ({e})") from None
    finally:
        inp.close()
    return out if keep else (w, h)


def _srgb_table(oiio):
    """(values (256,), linear (256,)) float32: the 8-bit values as OpenImageIO reads them as
    float, and srgb_to_linear of them."""
    buf = oiio.ImageBuf(oiio.ImageSpec(256, 1, 1, oiio.UINT8))
    buf.set_pixels(oiio.ROI(0, 256, 0, 1), np.arange(256, dtype=np.uint8).reshape(1, 256, 1))
    values = np.asarray(buf.get_pixels(oiio.FLOAT), np.float32).reshape(256)
    return values, srgb_to_linear(values)


def compose_atlas(atlas, max_size=MAX_TEXELS):
    """The one image (H, W, 3) float32, values as stored, that Mesh.atlas describes: each
    texture (RGB; grey repeated, alpha dropped) at its region, black between. Raises
    LimitError when the atlas exceeds `max_size` texels per side, InputError for a texture
    that is unreadable or not the size the atlas was packed for."""
    W, H = atlas["size"]
    if max(W, H) > max_size:
        raise LimitError(f"{atlas['regions'][0][0]}: the atlas of {len(atlas['regions'])} "
                         f"textures would be {W}x{H}, over {max_size} texels per side (raise it "
                         f"with {option_hint('--max-texels N')})")
    out = np.zeros((H, W, 3), np.float32)
    for path, (x, y, w, h) in atlas["regions"]:
        img = read_image(path, max_size, rgb=True)
        if img.shape[:2] != (h, w):
            raise InputError(f"{path}: changed while being read ({img.shape[1]}x{img.shape[0]}, "
                             f"was {w}x{h})")
        out[y:y + h, x:x + w] = img
    return out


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


# what every EXR facecli writes holds: linear light, Rec.709 primaries, D65 white (what the
# sRGB decoding of 8-bit textures gives). The colour space by its Color Interop Forum name, which
# OpenImageIO 3.1+ stores as the EXR attribute colorInteropID and reads back as oiio:ColorSpace
# (OIIO 3.0's "lin_rec709" is an alias of it); chromaticities as OpenEXR's standard attribute:
# red x y, green x y, blue x y, white x y (CIE 1931).
EXR_COLOR_SPACE = "lin_rec709_scene"
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)


# PNG's Up filter alone at zlib level 4: what a figure (flat colours on white) is written with,
# as small as libpng's default (each row's best of the five filters, level 6) within 3 % and in
# a third of the time (a registration figure: 0.13 -> 0.045 s, 414 -> 425 kB)
FIGURE_PNG = {"png:filter": 32, "png:compressionLevel": 4}


def write_image(path, pixels, metadata=None, figure=False):
    """Write (H, W, C) float pixels, atomically: EXR as 32-bit float, else 8-bit (PNG).

    An EXR is linear light in Rec.709 primaries (D65 white) and says so: oiio:ColorSpace
    EXR_COLOR_SPACE and the chromaticities attribute REC709_CHROMATICITIES.
    metadata: optional {name: str} stored as string attributes in the file's header.
    figure: a PNG is compressed as FIGURE_PNG says (the same pixels, written faster): for the
    pictures to look at (figures, texwarp's preview of a texture: 0.10 -> 0.04 s, 151 -> 173 kB
    for a 800x400 texture), not for images a stage reads back.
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
        spec.attribute("oiio:ColorSpace", EXR_COLOR_SPACE)
        spec.attribute("chromaticities", oiio.TypeDesc("float[8]"), REC709_CHROMATICITIES)
    else:
        for key, value in (FIGURE_PNG if figure else {"png:compressionLevel": 6}).items():
            spec.attribute(key, value)
    for key, value in (metadata or {}).items():
        spec.attribute(key, str(value))
    with atomic_path(path) as tmp:
        name = oiio_name(tmp, OutputError)
        out = oiio.ImageOutput.create(name)
        if out is None or not out.open(name, spec):
            raise OutputError(f"{path}: cannot write image "
                              f"({_write_reason(tmp, path, _error(oiio), pixels.nbytes)})")
        ok = out.write_image(pixels)
        error = _error(out)  # a PNG writer reports a failed write here, and returns True
        ok = out.close() and ok and not error
        error = error or _error(out)
        if not ok:
            raise OutputError(f"{path}: cannot write image "
                              f"({_write_reason(tmp, path, error, pixels.nbytes)})")


PROBE_BYTES = 1 << 20


def _write_reason(tmp, path, message, nbytes):
    """Why OpenImageIO could not write temporary file `tmp` (for `path`): the system's own
    reason when writing beside it fails now too (OpenImageIO's message has no errno: "No space
    left on device", "Disk quota exceeded", "Input/output error"; atomic.write_probe writes up
    to PROBE_BYTES, the image's size at most), else OpenImageIO's message's first line, naming
    `path`, not the temporary file."""
    from facecli.formats.atomic import write_probe

    reason = write_probe(Path(tmp).parent, min(nbytes, PROBE_BYTES))
    if reason:
        return reason
    first = (message or "unknown error").split(" Write error at")[0]
    return first.replace(str(tmp), str(path)).replace(Path(tmp).name, Path(path).name)


def read_metadata(path, name):
    """The string attribute `name` of an image file's header, or None."""
    import OpenImageIO as oiio

    try:
        inp = oiio.ImageInput.open(oiio_name(path))
    except InputError:
        return None
    if inp is None:
        return None
    try:
        value = inp.spec().getattribute(name)
    finally:
        inp.close()
    return value if isinstance(value, str) else None

