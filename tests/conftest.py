"""Make the flat top-level modules importable from tests/ and keep tests on 1 thread each."""
import os
import sys

# Several tests compare two computations with torch.equal. Without this, MKL may pick a
# different kernel path when the same data sits at another memory alignment, and the last
# bit can differ (seen once: tests/test_ablation.py::test_base_model_ignores_A_i_and_
# conditions_G_i_on_Z_i failed in 1 of 5 fresh-clone runs). It must be set before MKL loads.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

import torch  # noqa: E402  (after MKL_CBWR)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
torch.set_num_threads(1)
