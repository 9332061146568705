"""What solver libraries print never reaches stdout: OSQP's polishing chatter, for one."""

from __future__ import annotations

import subprocess
import sys
import threading


from kneeclinic.quiet_stdout import silenced_stdout

SCRIPT = """
import numpy as np, osqp, scipy.sparse as sp
from kneeclinic.control.condensed import LiftedLinearModel
from kneeclinic.control.mpc import CondensedMpc, MpcWeights
raw = osqp.OSQP()
raw.setup(P=sp.csc_matrix(np.eye(2)), q=np.array([0.1, 0.2]), A=sp.eye(2, format="csc"), l=-np.ones(2),
          u=np.ones(2), verbose=False, polishing=True)
raw.solve(raise_error=False)  # OSQP itself, unwrapped: prints its polishing note
print("--")
model = LiftedLinearModel(A=np.eye(2) * 0.9, B1=np.array([0.1, 0.0]), B2=np.zeros((2, 1)), C=np.array([1.0, 0.0]))
mpc = CondensedMpc(model, MpcWeights(horizon=5, r=10.0), solver="osqp")
for k in range(3):
    mpc.solve(np.zeros(2), np.full(5, 0.01 * k), np.zeros((5, 1)), 0.0)
print("only this line")
"""


def test_osqp_chatter_is_real_and_our_solver_wrapper_silences_it() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True).stdout
    before, after = out.split("--\n")
    assert "Polishing" in before
    assert after == "only this line\n"


def test_only_the_silenced_thread_is_silenced(capsys) -> None:
    inside = threading.Event()
    release = threading.Event()

    def noisy() -> None:
        with silenced_stdout():
            print("dropped")
            inside.set()
            release.wait(5)

    worker = threading.Thread(target=noisy)
    worker.start()
    inside.wait(5)
    print("kept")
    release.set()
    worker.join()
    assert capsys.readouterr().out == "kept\n"
