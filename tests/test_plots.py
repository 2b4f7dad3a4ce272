"""Plot helpers write real PNGs (signature and size checked) and their intervals are right."""
import numpy as np
import pytest

from fsrnn_jax import plots

# ----------------------------------------------------------------------------- plots

def test_confidence_intervals():
    scipy_stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 4, 9, 30):
        assert abs(plots.t_quantile(0.975, df) - scipy_stats.t.ppf(0.975, df)) < 1e-7
    x = np.array([[0.2, 0.4], [0.6, 0.4], [0.7, 0.5]])
    m, lo, hi = plots.mean_ci(x, axis=0)
    half = scipy_stats.t.ppf(0.975, 2) * x.std(0, ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(hi - m, half, rtol=1e-7)
    p, lo, hi = plots.wilson_interval(8, 10)
    np.testing.assert_allclose([lo, hi], [0.4902, 0.9433], atol=1e-4)  # Wilson 95%, 8/10


def test_aligned_band_leaves_out_steps_without_a_value():
    """Three episodes aligned at steps 1, 2, 0; step 0 of each is NaN (no foresight ran)."""
    x = np.array([[np.nan, 1.0, 2.0, 3.0],
                  [np.nan, 4.0, 5.0, 6.0],
                  [np.nan, 7.0, 8.0, 9.0]])
    # relative step r holds x[0, r+1], x[1, r+2], x[2, r] where they exist and are finite:
    # r=-2: none; -1: 4; 0: 1, 5; 1: 2, 6, 7; 2: 3, 8; 3: 9
    xs, mean, lo, hi = plots.aligned_band(x, np.array([1, 2, 0]), min_count=1)
    assert xs == [-1, 0, 1, 2, 3]
    np.testing.assert_allclose(mean, [4.0, 3.0, 5.0, 5.5, 9.0])
    assert lo[2] == pytest.approx(2.4) and hi[2] == pytest.approx(6.9)  # of 2, 6, 7
    xs3, mean3, _, _ = plots.aligned_band(x, np.array([1, 2, 0]))  # >= 3 values: r = 1 only
    assert xs3 == [1] and mean3 == [pytest.approx(5.0)]
    assert plots.aligned_band(x[:0], np.array([], int)) == ([], [], [], [])


def test_noise_scale_plot_takes_a_group_without_any_f(tmp_path):
    """A group whose every step is NaN (no foresight ran) draws nothing and warns of nothing."""
    import warnings
    f = np.full((4, 10), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path = plots.plot_noise_scale({"closed loop": {"none": (f, np.array([2, 3, 2, 4]))}},
                                      (0.05, 0.15), tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000 and path.endswith("f.png")


def test_plots_write_pngs(tmp_path):
    rng = np.random.default_rng(7)
    sig = b"\x89PNG"

    def ok(p):
        with open(p, "rb") as f:
            head = f.read(4)
        assert head == sig and (tmp_path / p).stat().st_size > 1000

    types = ["push", "pull", "slide"]
    demo = {t: np.cumsum(rng.standard_normal((5, 40, 2)), 1) for t in types}
    online = {t: [np.cumsum(rng.standard_normal((35, 2)), 0)] for t in types}
    ok(plots.plot_pca_trajectories(demo, online, tmp_path / "pca.png",
                                   explained_variance_ratio=[0.5, 0.3]))
    lyap = {"RNN": rng.standard_normal(80), "noise": rng.standard_normal((4, 80)),
            "foresight": rng.standard_normal((4, 80))}
    ok(plots.plot_lyapunov(lyap, {"grasp": 30, "door moves": [50, 55]}, tmp_path / "l1.png"))
    ok(plots.plot_lyapunov(lyap, {m: {"grasp": 30} for m in lyap}, tmp_path / "l2.png",
                           dt=0.05, stacked=False))
    bars = {"RNN": {t: rng.uniform(size=3) for t in types},
            "foresight": {t: 0.8 for t in types}}
    ok(plots.plot_success_bars(bars, tmp_path / "sub" / "bars.png", n_trials=20))
    batch = [1, 16, 256]
    loglog = {"steps/s": {"a": (batch, [1.0, 10.0, 50.0]), "b": (batch[:2], [2.0, 0.0])},
              "KiB": {"a": (batch, [9.0, 2.0, np.nan])}}  # 0 and NaN are left off the log axes
    ok(plots.plot_loglog(loglog, tmp_path / "loglog.png", "t"))
    f = rng.uniform(0.05, 0.15, (6, 30))
    ok(plots.plot_noise_scale({"demos": {"fsrnn": (f, np.array([10, 11, 9, 10, 12, -1]))},
                               "closed loop": {"success": (f[:3], np.array([8, 9, 10])),
                                               "failure": (f[3:], np.array([-1, -1, -1]))}},
                              (0.05, 0.15), tmp_path / "f.png", "noise scale"))
    # a title longer than the axes is wrapped onto several lines, not cut at the edge
    long = ("largest per-step Lyapunov exponent, driven map, online episodes "
            "(final epoch, all seeds)")
    fig = plots._new_figure((4, 3))
    ax = fig.add_subplot(1, 1, 1)
    plots._set_title(ax, long)
    assert ax.get_title().count("\n") >= 1 and ax.get_title().replace("\n", " ") == long
    fig.canvas.draw()
    box = ax.title.get_window_extent(fig.canvas.get_renderer())
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width




def test_pooled_success_and_effects_plots(tmp_path):
    rng = np.random.default_rng(8)
    epochs = np.array([100, 200, 300])
    curves = {"srnn": rng.uniform(size=(4, 5, 3)), "fsrnn": rng.uniform(size=(4, 5, 3))}
    p = plots.plot_success_vs_epoch_pooled(epochs, curves, tmp_path / "pooled.png", "t",
                                           n_boot=200)
    with open(p, "rb") as f:
        assert f.read(4) == b"\x89PNG"
    with pytest.raises(ValueError, match="sets, seeds"):
        plots.plot_success_vs_epoch_pooled(epochs, {"x": np.zeros((4, 3))}, tmp_path / "b.png")
    with pytest.raises(ValueError, match="NaN"):
        plots.plot_success_vs_epoch_pooled(epochs, {"x": np.full((2, 2, 3), np.nan)},
                                           tmp_path / "c.png")
    eff = {"fsrnn - srnn": {"mean": 0.12, "lo": 0.03, "hi": 0.2},
           "fsrnn - noise_rnn": {"mean": -0.02, "lo": -0.1, "hi": 0.07}}
    p = plots.plot_effects(eff, tmp_path / "sub" / "effects.png", "paired differences")
    assert (tmp_path / "sub" / "effects.png").stat().st_size > 1000 and p.endswith(".png")
    with pytest.raises(ValueError, match="lacks"):
        plots.plot_effects({"a": {"mean": 0.1, "lo": None, "hi": 0.2}}, tmp_path / "d.png")
    # no interval (one demonstration set): the mean alone
    assert plots.plot_effects({"a": {"mean": 0.1, "lo": None, "hi": None}}, tmp_path / "f.png")
    with pytest.raises(ValueError, match="at least one"):
        plots.plot_effects({}, tmp_path / "e.png")
