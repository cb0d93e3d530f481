"""The Python Chefer reference on cases worked by hand."""

import numpy as np

from attnscope_recorder.relevancy import chefer, readout_row


def test_one_layer_is_identity_plus_positive_part():
    a = np.array([[[[1.0, 0.0], [0.25, 0.75]]]])          # [L=1, H=1, 2, 2]
    g = np.array([[[[2.0, 5.0], [-4.0, 2.0]]]])
    # Ā = max(0, g*a) = [[2, 0], [0, 1.5]]; R = I + Ā
    np.testing.assert_allclose(chefer(a, g), [[3.0, 0.0], [0.0, 2.5]])
    np.testing.assert_allclose(readout_row(a, g, 1), [0.0, 0.0])


def test_two_layers_two_heads_first_to_last():
    a = np.array([
        [[[1.0, 0.0], [0.5, 0.5]], [[1.0, 0.0], [1.0, 0.0]]],
        [[[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.5, 0.5]]],
    ])
    g = np.array([
        [[[1.0, 1.0], [2.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]]],
        [[[1.0, 1.0], [1.0, 3.0]], [[-1.0, 1.0], [1.0, 1.0]]],
    ])
    a1 = np.array([[1.0, 0.0], [1.0, 0.25]])             # mean_h max(0, g*a), layer 0
    a2 = np.array([[0.5, 0.0], [0.25, 1.75]])            # layer 1 (the -1 is clipped)
    r = np.eye(2)
    r = r + a1 @ r
    r = r + a2 @ r
    np.testing.assert_allclose(chefer(a, g), r)
    # Order matters: last-to-first gives another matrix here.
    r2 = np.eye(2)
    r2 = r2 + a2 @ r2
    r2 = r2 + a1 @ r2
    assert not np.allclose(r, r2)
    row = readout_row(a, g, 1)
    assert row[1] == 0.0 and row[0] == r[1, 0]
