"""Test session set-up: everything runs offline (no Hugging Face hub); under pytest-xdist (`make test` runs
two workers on the two cores) each worker and the CLIs it starts use one torch thread, since two
processes of two threads each on two cores thrash."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["HF_DATASETS_OFFLINE"] = "1"
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by the subprocesses' torch at start

    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
