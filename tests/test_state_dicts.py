"""The torch-free `torch.save` reader against torch itself, and its refusal of foreign pickles."""

import io
import os
import pickle
import zipfile

import ml_dtypes
import numpy as np
import pytest

from effgrot_jax.state_dicts import load_torch_state_dict


def test_matches_torch_for_dtypes_strides_offsets_and_shared_storage(tmp_path):
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(0)
    base = torch.randn(10, 6, generator=gen)
    state = {
        "half": torch.randn(3, 4, generator=gen).half(),
        "float": torch.randn(2, 3, 3, 3, generator=gen),
        "bf16": torch.randn(5, generator=gen).bfloat16(),
        "long": torch.arange(-3, 9),
        "transposed": base.t(),  # strides (1, 6)
        "offset_slice": base[2:5, 1:4],  # same storage as `transposed`, offset 13
        "scalar": torch.tensor(2.5),
        "empty": torch.zeros(0, 4),
        "parameter": torch.nn.Parameter(torch.ones(2, 2)),
    }
    path = tmp_path / "state.pth"
    torch.save(state, path)
    loaded = load_torch_state_dict(path)
    assert set(loaded) == set(state)
    for key, tensor in state.items():
        expected = tensor.detach().float().numpy() if key == "bf16" else tensor.detach().numpy()
        got = loaded[key].astype(np.float32) if key == "bf16" else loaded[key]
        assert got.shape == tuple(tensor.shape), key
        np.testing.assert_array_equal(got, expected, err_msg=key)
    assert loaded["half"].dtype == np.float16
    assert loaded["bf16"].dtype == ml_dtypes.bfloat16
    assert loaded["long"].dtype == np.int64


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo should-not-run",))


def _zip_with_pickle(path, payload: bytes):
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/data.pkl", payload)
        archive.writestr("archive/byteorder", "little")


def test_refuses_globals_outside_a_state_dict(tmp_path):
    path = tmp_path / "evil.pth"
    _zip_with_pickle(path, pickle.dumps({"x": _RunsCode()}, protocol=2))
    with pytest.raises(pickle.UnpicklingError, match="refusing to load global"):
        load_torch_state_dict(path)


def test_rejects_non_zip_and_non_tensor_content(tmp_path):
    not_zip = tmp_path / "legacy.pth"
    not_zip.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ValueError, match="not a zip-format"):
        load_torch_state_dict(not_zip)
    no_tensors = tmp_path / "plain.pth"
    buffer = io.BytesIO()
    pickle.dump({"a": 1}, buffer, protocol=2)
    _zip_with_pickle(no_tensors, buffer.getvalue())
    with pytest.raises(ValueError, match="flat state dict of tensors"):
        load_torch_state_dict(no_tensors)
