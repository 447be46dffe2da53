"""Hostile checkpoints for the converter's tests (docs/reliability.md item 2).

Every file looks like a `torch.save` archive (a top folder with data.pkl, data/<key>, byteorder, version), and each
carries one attack. Pickle payloads are written opcode by opcode so that they are exactly what an attacker would
ship; the ones that execute code (os.system, builtins.eval, INST, OBJ, NEWOBJ) really would run `touch MARKER` under
`pickle.loads`, which tests/test_hostile.py demonstrates in a throw-away directory. The converter must reject all of
them without executing anything and within bounded memory and time.

`python -m trajgraph_ref hostile -o DIR` writes the corpus and a manifest (expected.json: file -> a substring of
the converter's error message). Output is byte-reproducible (fixed zip timestamps, no randomness).
"""

from __future__ import annotations

import io
import json
import os
import struct
import zipfile

MARKER = "TRAJGRAPH_PWNED"
DATE = (2020, 1, 1, 0, 0, 0)


def _u32(v: int) -> bytes:
    return struct.pack("<I", v)


def _str(s: str) -> bytes:
    b = s.encode()
    return b"X" + _u32(len(b)) + b


def _tensor_pickle(numel: int, size: tuple, stride: tuple, offset: int = 0, key: str = "0") -> bytes:
    """A state dict {'w': tensor} in the exact opcode shape torch.save uses."""
    def ints(vals):
        out = b""
        for v in vals:
            out += b"J" + struct.pack("<i", v)
        return out
    tup = {0: b")", 1: b"\x85", 2: b"\x86", 3: b"\x87"}
    return (b"\x80\x02ccollections\nOrderedDict\nq\x00)Rq\x01("
            + _str("w")
            + b"ctorch._utils\n_rebuild_tensor_v2\nq\x02("
            + b"(" + _str("storage") + b"ctorch\nFloatStorage\nq\x03" + _str(key) + _str("cpu") + ints([numel]) + b"tq\x04Q"
            + ints([offset])
            + ints(size) + tup[len(size)]
            + ints(stride) + tup[len(stride)]
            + b"\x89" + b"ccollections\nOrderedDict\nq\x05)R"
            + b"tq\x06R"
            + b"u.")


def _archive(pkl: bytes, storages: dict | None = None, names: dict | None = None,
             deflate: set | None = None) -> bytes:
    """A torch.save-shaped zip. `names` maps logical names to the names written (to inject bad ones)."""
    storages = storages or {}
    names = names or {}
    deflate = deflate or set()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        def put(name, data):
            info = zipfile.ZipInfo(names.get(name, name), date_time=DATE)
            info.compress_type = zipfile.ZIP_DEFLATED if name in deflate else zipfile.ZIP_STORED
            z.writestr(info, data)
        put("archive/data.pkl", pkl)
        put("archive/byteorder", b"little")
        for key, data in storages.items():
            put(f"archive/data/{key}", data)
        put("archive/version", b"3\n")
    return buf.getvalue()


def _duplicate_central_entry(data: bytes, src_name: str, new_name: str) -> bytes:
    """Adds a central-directory entry `new_name` that points at the local header of `src_name` (overlap bomb)."""
    eocd = data.rfind(b"PK\x05\x06")
    cd_size, cd_off = struct.unpack_from("<II", data, eocd + 12)
    cd = data[cd_off:cd_off + cd_size]
    pos = 0
    while pos < len(cd):
        n, x, c = struct.unpack_from("<HHH", cd, pos + 28)
        if cd[pos + 46:pos + 46 + n] == src_name.encode():
            entry = bytearray(cd[pos:pos + 46 + n + x + c])
            break
        pos += 46 + n + x + c
    else:
        raise KeyError(src_name)
    nn = new_name.encode()
    struct.pack_into("<H", entry, 28, len(nn))
    entry = bytes(entry[:46]) + nn + bytes(entry[46 + n:])
    new_cd = cd + entry
    count = struct.unpack_from("<H", data, eocd + 10)[0] + 1
    eocd_rec = bytearray(data[eocd:])
    struct.pack_into("<HHII", eocd_rec, 8, count, count, len(new_cd), cd_off)
    return data[:cd_off] + new_cd + bytes(eocd_rec)


def _extend_entry(data: bytes, name: str, extra: int) -> bytes:
    """Grows an entry's sizes in the central directory so that its data run over the next entry's header."""
    eocd = data.rfind(b"PK\x05\x06")
    cd_size, cd_off = struct.unpack_from("<II", data, eocd + 12)
    out = bytearray(data)
    pos = cd_off
    while pos < cd_off + cd_size:
        n, x, c = struct.unpack_from("<HHH", out, pos + 28)
        if out[pos + 46:pos + 46 + n] == name.encode():
            csize, usize = struct.unpack_from("<II", out, pos + 20)
            struct.pack_into("<II", out, pos + 20, csize + extra, usize + extra)
            return bytes(out)
        pos += 46 + n + x + c
    raise KeyError(name)


def _declare_size(data: bytes, name: str, size: int) -> bytes:
    """Overwrites an entry's declared uncompressed size in its local header and central-directory entry."""
    out = bytearray(data)
    for sig, size_at, name_len_at, name_at in ((b"PK\x03\x04", 22, 26, 30), (b"PK\x01\x02", 24, 28, 46)):
        pos = out.find(sig)
        while pos >= 0:
            n = struct.unpack_from("<H", out, pos + name_len_at)[0]
            if out[pos + name_at:pos + name_at + n] == name.encode():
                struct.pack_into("<I", out, pos + size_at, size)
            pos = out.find(sig, pos + 4)
    return bytes(out)


def corpus() -> dict:
    """file name -> (bytes, expected error substring)."""
    touch = f"touch {MARKER}"
    good_storage = {"0": struct.pack("<4f", 1, 2, 3, 4)}
    files = {}

    files["reduce_os_system.pt"] = (_archive(
        b"\x80\x02cos\nsystem\nq\x00" + _str(touch) + b"\x85R."), "global os.system")
    files["reduce_builtins_eval.pt"] = (_archive(
        b"\x80\x04" + b"\x8c\x08builtins\x8c\x04eval\x93" + _str(f"__import__('os').system('{touch}')") + b"\x85R."),
        "global builtins.eval")
    files["inst_os_system.pt"] = (_archive(b"\x80\x02(" + _str(touch) + b"ios\nsystem\n."), "INST")
    files["obj_os_system.pt"] = (_archive(b"\x80\x02(cos\nsystem\n" + _str(touch) + b"o."), "global os.system")
    files["newobj_popen.pt"] = (_archive(
        b"\x80\x02csubprocess\nPopen\n(" + _str("touch") + _str(MARKER) + b"lq\x00\x85\x81."),
        "global subprocess.Popen")
    # NEWOBJ even on an allowlisted class: object construction is outside the closed opcode set.
    files["newobj_ordereddict.pt"] = (_archive(b"\x80\x02ccollections\nOrderedDict\n)\x81."), "NEWOBJ")
    files["huge_binunicode.pt"] = (_archive(b"\x80\x02X\xff\xff\xff\x7fabc"), "string length")
    files["huge_binbytes8.pt"] = (_archive(b"\x80\x04\x8e" + struct.pack("<Q", 1 << 62) + b"abc"), "bytes length")
    # Billion laughs: 40 nested lists of 10 references each to the previous one (stopped at the nesting depth
    # limit, 32, before any sharing is walked).
    laughs = b"\x80\x02" + _str("lol") + b"q\x000"
    for i in range(40):
        laughs += b"(" + (b"h" + bytes([i])) * 10 + b"l" + b"q" + bytes([i + 1]) + b"0"
    laughs += b"h" + bytes([40]) + b"."
    files["memo_amplification.pt"] = (_archive(laughs), "nesting depth")
    files["deep_marks.pt"] = (_archive(b"\x80\x02" + b"(" * 100_000 + b"."), "mark depth")
    files["storage_smaller_than_tensor.pt"] = (_archive(
        _tensor_pickle(1_000_000, (1000, 1000), (1000, 1)), good_storage), "storage 0 has 16 bytes")
    files["view_out_of_storage.pt"] = (_archive(_tensor_pickle(4, (4, 4), (4, 1)), good_storage), "reaches element")
    files["view_offset_overflow.pt"] = (_archive(
        _tensor_pickle(4, (2,), (2**31 - 1,), offset=2**31 - 1), good_storage), "reaches element")
    # A stride-0 (expanded) view: 4 stored floats claimed as 2^28 elements (1 GiB once materialised).
    files["expanded_view_1gib.pt"] = (_archive(_tensor_pickle(4, (1 << 14, 1 << 14), (0, 0)), good_storage),
                                      "view expansion")
    files["missing_storage.pt"] = (_archive(_tensor_pickle(4, (4,), (1,), key="7"), good_storage), "missing")
    files["zip_bomb.pt"] = (_archive(_tensor_pickle(4, (4,), (1,)), {"0": bytes(64 << 20)}, deflate={"archive/data/0"}),
                            "zip bomb")
    # The same bomb declaring a 16-byte entry: inflation stops at the declared size instead of trusting the stream.
    files["zip_bomb_lying_size.pt"] = (_declare_size(files["zip_bomb.pt"][0], "archive/data/0", 16), "corrupt deflate")
    files["zip_slip.pt"] = (_archive(_tensor_pickle(4, (4,), (1,)), good_storage,
                                     names={"archive/data/0": "archive/../../evil"}), "unsafe")
    files["absolute_name.pt"] = (_archive(_tensor_pickle(4, (4,), (1,)), good_storage,
                                          names={"archive/version": "/tmp/evil"}), "unsafe")
    base = _archive(_tensor_pickle(4, (4,), (1,)), good_storage)
    files["shared_local_header.pt"] = (_duplicate_central_entry(base, "archive/data/0", "archive/data/1"), "disagrees")
    files["overlapping_entries.pt"] = (_extend_entry(base, "archive/data/0", 40), "overlaps")
    files["trailing_after_stop.pt"] = (_archive(b"\x80\x02}." + b"junk"), "after STOP")
    files["not_a_state_dict.pt"] = (_archive(b"\x80\x02]."), "not a dict")
    files["truncated_pickle.pt"] = (_archive(_tensor_pickle(4, (4,), (1,))[:40]), "truncated")
    files["bad_crc.pt"] = (base.replace(struct.pack("<4f", 1, 2, 3, 4), struct.pack("<4f", 1, 2, 3, 5)), "CRC-32")
    return files


def write_corpus(out_dir: str) -> None:
    os.makedirs(out_dir, exist_ok=True)
    expected = {}
    for name, (data, err) in sorted(corpus().items()):
        with open(os.path.join(out_dir, name), "wb") as f:
            f.write(data)
        expected[name] = err
    with open(os.path.join(out_dir, "expected.json"), "w") as f:
        json.dump({"marker": MARKER, "errors": expected}, f, indent=1, sort_keys=True)
        f.write("\n")

