"""Byte-reproducible torch.save.

torch.save (zip format) records a random `.data/serialization_id` in every archive, so two saves of the same state
dict differ. The golden fixtures must regenerate byte-identically, so after saving we overwrite that record with a
same-length decimal string derived from the archive's other contents and fix the two CRC-32 fields that cover it.
Everything else (entry order, 64-byte data alignment, timestamps fixed at 1980) is already deterministic.
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
import zipfile
import zlib

import torch

_LOCAL = b"PK\x03\x04"
_CENTRAL = b"PK\x01\x02"


def _content_digits(zf: zipfile.ZipFile, skip: str, n: int) -> bytes:
    h = hashlib.sha256()
    for info in zf.infolist():
        if info.filename == skip:
            continue
        h.update(info.filename.encode())
        h.update(zf.read(info.filename))
    digits = str(int.from_bytes(h.digest(), "big"))
    while len(digits) < n:
        digits += digits
    return digits[:n].encode()


def _fix_serialization_id(data: bytearray) -> None:
    import io
    zf = zipfile.ZipFile(io.BytesIO(bytes(data)))
    target = next((i for i in zf.infolist() if i.filename.endswith(".data/serialization_id")), None)
    if target is None:
        return
    if target.compress_type != zipfile.ZIP_STORED:
        raise RuntimeError("serialization_id is compressed; cannot patch in place")
    off = target.header_offset
    if data[off:off + 4] != _LOCAL:
        raise RuntimeError("unexpected zip layout")
    name_len, extra_len = struct.unpack_from("<HH", data, off + 26)
    start = off + 30 + name_len + extra_len
    size = target.file_size
    new = _content_digits(zf, target.filename, size)
    data[start:start + size] = new
    crc = zlib.crc32(new) & 0xFFFFFFFF
    struct.pack_into("<I", data, off + 14, crc)
    name = target.filename.encode()
    pos = data.find(_CENTRAL)
    while pos >= 0:
        n_len, e_len, c_len = struct.unpack_from("<HHH", data, pos + 28)
        if data[pos + 46:pos + 46 + n_len] == name:
            struct.pack_into("<I", data, pos + 16, crc)
            break
        pos = data.find(_CENTRAL, pos + 46 + n_len + e_len + c_len)
    else:
        raise RuntimeError("central directory entry for serialization_id not found")


def save_reproducible(obj, path: str) -> None:
    """torch.save(obj, path) with a content-derived serialization id; written to a temporary file and renamed."""
    d = os.path.dirname(os.path.abspath(path))
    stem = os.path.splitext(os.path.basename(path))[0]
    tmpdir = tempfile.mkdtemp(prefix=".tmp-", dir=d)
    try:
        # torch names the archive's top folder after the file stem; save under the final stem.
        tmp = os.path.join(tmpdir, stem + ".pt")
        torch.save(obj, tmp)
        with open(tmp, "rb") as f:
            data = bytearray(f.read())
        _fix_serialization_id(data)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        zipfile.ZipFile(tmp).testzip()
        os.replace(tmp, path)
    finally:
        for name in os.listdir(tmpdir):
            os.unlink(os.path.join(tmpdir, name))
        os.rmdir(tmpdir)
