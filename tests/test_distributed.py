"""Data-parallel training (torchrun's DDP, two CPU ranks over gloo): the ranks train on
different shards of the examples, so their networks stay equal only if the gradients are
averaged across them. The test fails when they are not: a control run with the gradient
exchange switched off must end with different networks."""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

WORKER = '''
import sys, torch, torch.nn.parallel
sys.path.insert(0, {tests!r})
from test_training import _tiny_config
import pointvotenet.training.train as training

sync = {sync!r}
seen = []

class Recorded(torch.nn.parallel.DistributedDataParallel):
    def __init__(self, module, *args, **kwargs):
        super().__init__(module, *args, **kwargs)
        seen.append(module)
        self.require_backward_grad_sync = sync

    def forward(self, *args, **kwargs):
        if not sync:
            with self.no_sync():
                return super().forward(*args, **kwargs)
        return super().forward(*args, **kwargs)

torch.nn.parallel.DistributedDataParallel = Recorded
training.train({data!r}, 1, {run!r}, _tiny_config(2), cache_dir={cache!r}, progress=False, log=lambda *_: None)
rank = torch.distributed.get_rank()
torch.save({{k: v.detach().clone() for k, v in seen[0].named_parameters()}}, {out!r} + f"/rank{{rank}}.pt")
'''


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_on_two_ranks(tiny_synth, tmp_path: Path, sync: bool) -> list[dict]:
    import torch

    out = tmp_path / ("sync" if sync else "nosync")
    out.mkdir()
    script = out / "worker.py"
    script.write_text(WORKER.format(tests=str(Path(__file__).parent), sync=sync, data=str(tiny_synth),
                                    run=str(out / "run"), cache=str(out / "cache"), out=str(out)))
    port = _free_port()
    procs = []
    for rank in range(2):
        env = dict(os.environ, WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                   MASTER_PORT=str(port), OMP_NUM_THREADS="1")
        procs.append(subprocess.Popen([sys.executable, str(script)], env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    return [torch.load(out / f"rank{r}.pt") for r in range(2)]


def _max_difference(a: dict, b: dict) -> float:
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a if a[k].is_floating_point())


@pytest.mark.skipif(sys.platform != "linux", reason="gloo over localhost, as CI runs it")
def test_gradients_are_synchronised_across_ranks(tiny_synth, tmp_path):
    synced = _train_on_two_ranks(tiny_synth, tmp_path, sync=True)
    # The learnt weights; batch norm's running statistics are each rank's own between the
    # broadcasts DDP makes at each forward pass, and the checkpoint keeps rank 0's.
    assert _max_difference(*synced) < 1e-6  # two ranks, two shards, one network
    unsynced = _train_on_two_ranks(tiny_synth, tmp_path, sync=False)
    assert _max_difference(*unsynced) > 1e-4  # the control: without the exchange they drift apart
    assert json.loads((tmp_path / "sync" / "run" / "metrics.jsonl").read_text().splitlines()[-1])["epoch"] == 2
