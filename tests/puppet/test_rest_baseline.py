"""RestBaseline: an expression's false level at rest is removed from a weight stream, its motion kept."""

from __future__ import annotations

import numpy as np

from scanrig.puppet import RestBaseline

FPS = 30.0


def test_a_constant_false_level_is_removed_and_the_motion_kept():
    t = np.arange(600) / FPS  # 20 s
    truth = np.zeros((len(t), 2))
    truth[150:170, 0] = 1.0  # a blink of 0.67 s
    truth[300:420, 1] = np.sin(np.linspace(0, np.pi, 120))  # a smile rising and falling over 4 s
    solved = np.clip(truth * 0.8 + [0.6, 0.1], 0, 1)  # the solve holds blink at 0.6, smile at 0.1
    rest = RestBaseline(2)
    out = np.stack([rest(w, ti) for w, ti in zip(solved, t)])
    np.testing.assert_allclose(out[:60], solved[:60], atol=1e-6)  # the first 2 s: nothing known yet
    still = (truth.sum(axis=1) == 0) & (t >= 4.0)
    assert np.abs(out[still]).max() < 1e-6  # zero at rest once warmed up
    assert out[155:165, 0].min() > 0.35  # the blink still shows: 1.0 after the clip, less the 0.6 rest level
    np.testing.assert_allclose(out[300:420, 1], np.clip(0.8 * truth[300:420, 1], 0, 1), atol=1e-6)  # not rescaled
    np.testing.assert_allclose(rest.level, [0.6, 0.1], atol=1e-6)
    assert out.dtype == np.float32 and out.min() >= 0.0 and out.max() <= 1.0


def test_it_is_causal_and_forgets_after_its_window():
    rest = RestBaseline(1, seconds=2.0, warmup=0.0)
    first = rest(np.array([0.5]), 0.0)
    assert first[0] == 0.0  # the first frame is its own rest level
    for i in range(1, 120):  # 4 s at 0
        rest(np.array([0.0]), i / FPS)
    assert rest.level[0] == 0.0  # the early 0.5 has left the window
    assert rest(np.array([0.7]), 4.0)[0] == np.float32(0.7)
    rest.reset()
    assert rest.level[0] == 0.0 and rest(np.array([0.3]), 0.0)[0] == 0.0
