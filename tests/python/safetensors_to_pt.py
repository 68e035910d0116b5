"""Writes a safetensors file as a PyTorch zip checkpoint (the torch.save format), without torch.

The layout is what torch.save produces: <archive>/data.pkl (pickle protocol 2 of an
OrderedDict name -> tensor, each tensor reduced through torch._utils._rebuild_tensor_v2 with a
persistent-id storage ('storage', torch.FloatStorage, key, 'cpu', numel)), <archive>/data/<key>
raw little-endian storages, <archive>/version and <archive>/byteorder. Only the Python standard
library is used, so the test needs no torch install.

usage: safetensors_to_pt.py IN.safetensors OUT.pt [--wrap KEY]
"""
import collections
import json
import pickle
import struct
import sys
import types
import zipfile

# Stand-ins for the torch globals the pickle references by name.
torch = types.ModuleType("torch")
torch_utils = types.ModuleType("torch._utils")


class FloatStorage:
    pass


FloatStorage.__module__ = "torch"
torch.FloatStorage = FloatStorage


def _rebuild_tensor_v2(*args):
    raise RuntimeError("stand-in only")


_rebuild_tensor_v2.__module__ = "torch._utils"
torch_utils._rebuild_tensor_v2 = _rebuild_tensor_v2
torch._utils = torch_utils
sys.modules["torch"] = torch
sys.modules["torch._utils"] = torch_utils


class Storage:
    def __init__(self, key, numel):
        self.key, self.numel = key, numel


class FakeTensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, shape

    def __reduce__(self):
        stride = []
        acc = 1
        for d in reversed(self.shape):
            stride.append(acc)
            acc *= d
        stride = tuple(reversed(stride))
        return (_rebuild_tensor_v2, (self.storage, 0, tuple(self.shape), stride, False, collections.OrderedDict()))


class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", FloatStorage, obj.key, "cpu", obj.numel)
        return None


def main():
    src, dst = sys.argv[1], sys.argv[2]
    wrap = sys.argv[4] if len(sys.argv) > 4 and sys.argv[3] == "--wrap" else None
    raw = open(src, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    header.pop("__metadata__", None)
    data = raw[8 + n :]
    state = collections.OrderedDict()
    blobs = {}
    for i, (name, info) in enumerate(sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0])):
        if info["dtype"] != "F32":
            raise SystemExit(f"only F32 supported, {name} is {info['dtype']}")
        lo, hi = info["data_offsets"]
        numel = (hi - lo) // 4
        key = str(i)
        blobs[key] = data[lo:hi]
        state[name] = FakeTensor(Storage(key, numel), info["shape"])
    obj = {wrap: state} if wrap else state
    archive = "archive"
    with zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as z:
        buf = __import__("io").BytesIO()
        Pickler(buf, protocol=2).dump(obj)
        z.writestr(f"{archive}/data.pkl", buf.getvalue())
        z.writestr(f"{archive}/byteorder", "little")
        for key, blob in blobs.items():
            z.writestr(f"{archive}/data/{key}", blob)
        z.writestr(f"{archive}/version", "3\n")


if __name__ == "__main__":
    main()
