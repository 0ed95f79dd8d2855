"""Writes the NumPy fixtures of tests/npy_files.rs with NumPy itself (run: python make.py).

One model (3 states, 2 actions) saved in several layouts and dtypes; the test reads every
folder and checks each gives the same model as the numbers below.
"""
import os

import numpy as np

P = np.array(
    [
        [[0.5, 0.5, 0.0], [0.0, 0.25, 0.75]],
        [[1.0, 0.0, 0.0], [0.125, 0.375, 0.5]],
        [[0.0, 0.0, 1.0], [0.5, 0.0, 0.5]],
    ]
)
c = np.array([[1.0, 2.0], [0.0, -3.0], [4.0, 0.5]])
c_int = np.array([[1, 2], [0, -3], [4, 7]])
available = np.array([[1, 1], [1, 0], [1, 1]])
# A state does not list transitions for an action it does not offer.
P_masked = P.copy()
P_masked[1, 1] = 0.0


def save(folder, **arrays):
    os.makedirs(folder, exist_ok=True)
    for name, a in arrays.items():
        np.save(os.path.join(folder, name + ".npy"), a)


here = os.path.dirname(os.path.abspath(__file__))
save(os.path.join(here, "c-order-f8"), P=P, c=c)
save(
    os.path.join(here, "fortran-order"),
    P=np.asfortranarray(P),
    c=np.asfortranarray(c),
)
save(os.path.join(here, "big-endian"), P=P.astype(">f8"), c=c.astype(">f4"))
save(
    os.path.join(here, "integers-and-mask"),
    P=P_masked.astype("<f4"),
    r=c_int.astype(np.int16),
    available=available.astype(np.bool_),
)
save(
    os.path.join(here, "unsigned-mask"),
    P=P_masked,
    c=c,
    available=available.astype(np.uint8),
)
