"""The base install (`pip install lac-rl`, no extras) loads and runs an ONNX policy, with no JAX at all."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_base_install_serves_an_onnx_policy(exported_runs, tmp_path):
    venv = tmp_path / "base-venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    check = textwrap.dedent(f"""
        import importlib.util, sys
        import numpy as np
        import lac
        missing = [m for m in ('jax', 'flax', 'tensorflow', 'optax', 'ogbench', 'onnx')
                   if importlib.util.find_spec(m)]
        assert not missing, f'base install has {{missing}}'
        p = lac.load({str(exported_runs["lac-s"]["onnx"])!r})
        assert p.integrity == 'verified', p.integrity
        data = bytearray(open({str(exported_runs["lac-s"]["onnx"])!r}, 'rb').read())
        data[len(data) // 2] ^= 0x01  # one bit in the weights
        open('flipped.onnx', 'wb').write(bytes(data))
        try:
            lac.load('flipped.onnx')
            raise SystemExit('a corrupted ONNX file was served')
        except lac.LoadError as e:
            assert 'integrity check' in str(e), e
        a = p.act(np.zeros(55))
        b = p.act(np.zeros((4, 55)))
        assert a.shape == (5,) and b.shape == (4, 5) and a.dtype == np.float32
        print('ok', p.backend, p.action_space)
    """)
    r = subprocess.run([str(py), "-c", check], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("ok onnxruntime")
