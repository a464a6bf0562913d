"""Ingest a bag, and SIGKILL this very process at one point of the dataset write:

    kill_during_write.py after-observations|between-renames BAG SPEC OUTPUT

``after-observations``: once observations.npy is on disk, the other arrays and
meta.json not yet; ``between-renames``: once an existing dataset has been moved
aside, before the new one is renamed in. A kill at an exact point, where a
racing external kill would land anywhere in a write that takes milliseconds.
The write itself is the real one (oil_nodes.dataset.write_dataset)."""

import os
import signal
import sys

import numpy as np

from oil_nodes import dataset
from oil_nodes.ingest import ingest

when, bag, spec, output = sys.argv[1:5]
real_save, real_replace = np.save, os.replace


def save(file, arr, *args, **kwargs):
    real_save(file, arr, *args, **kwargs)
    if when == "after-observations" and str(file).endswith("observations.npy"):
        os.kill(os.getpid(), signal.SIGKILL)


def replace(src, dst, *args, **kwargs):
    real_replace(src, dst, *args, **kwargs)
    if when == "between-renames" and ".old-" in str(dst):
        os.kill(os.getpid(), signal.SIGKILL)


dataset.np.save = save
dataset.os.replace = replace
ingest([bag], spec, output)
sys.exit("not killed: the write took another path than this helper knows")
