"""ahead.Pool and the jobs built for it: a program compiled ahead in another thread is the one
its later call runs (that call compiles nothing), errors reach the caller, and a thread's own
compiles are told apart from other threads'."""
import dataclasses
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances

from fsrnn_jax import ahead, compile_time, multiseed, pipeline, study, workdir
from fsrnn_jax import models as M
from fsrnn_jax import train as T
from fsrnn_jax.normalize import JointNormalizer


def test_this_thread_leaves_out_other_threads_compiles():
    f = jax.jit(lambda x: jnp.sin(x) * 5.0 - 1.0)
    spec = jax.ShapeDtypeStruct((11,), jnp.float32)
    with compile_time.measure(this_thread=True) as mine, compile_time.measure() as every:
        t = threading.Thread(target=lambda: f.lower(spec).compile())
        t.start()
        t.join()
    assert (mine.programs, every.programs) == (0, 1)
    assert every.names == ["jit(<lambda>)"]


def test_a_program_compiled_ahead_is_the_one_its_call_runs():
    f = jax.jit(lambda x, y: jnp.tanh(x) @ y + 0.5)
    x, y = np.ones((3, 4), np.float32), np.ones((4, 2), np.float32)
    with ahead.Pool(2) as pool:
        pool.submit("f", lambda: f.lower(jax.ShapeDtypeStruct(x.shape, x.dtype),
                                         jax.ShapeDtypeStruct(y.shape, y.dtype)).compile())
        job = pool.wait("f")
        assert "f" in pool and "g" not in pool
    assert job.compile.programs == 1 and job.seconds >= job.compile.seconds > 0
    assert pool.stats == {"f": job} and job.to_dict()["programs"] == 1
    with compile_time.measure() as call:
        np.testing.assert_allclose(f(x, y), np.tanh(x) @ y + 0.5, rtol=1e-6)
    assert call.programs == 0
    with compile_time.measure() as other:      # another shape: not what was compiled ahead
        f(x[:2], y).block_until_ready()
    assert other.programs == 1


def test_stats_in_submission_order_and_the_total_spans_the_jobs():
    lines = []
    with ahead.Pool(2, report=lines.append) as pool:
        pool.submit("slow", lambda: time.sleep(0.3))
        pool.submit("fast", lambda: None)
        pool.wait("fast")
        assert list(pool.stats) == ["fast"]        # only the finished ones
        pool.wait("slow")
    assert list(pool.stats) == ["slow", "fast"]
    assert lines[0].startswith("compiled ahead: fast in ") and "0 programs" in lines[0]
    jobs = {"a": ahead.Job(10.0, 14.0, compile_time.CompileStats(seconds=3.0, programs=2)),
            "b": ahead.Job(11.0, 12.5, compile_time.CompileStats(seconds=1.0, programs=1,
                                                                 cache_hits=1))}
    total = ahead.summary(jobs)["total"]
    assert total["wall_s"] == 4.0                 # 10 .. 14, not 4 + 1.5
    assert (total["seconds"], total["programs"], total["cache_hits"]) == (4.0, 3, 1)
    assert ahead.summary({}) == {}


def test_leaving_on_an_error_does_not_wait_for_running_jobs():
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="stop"):
        with ahead.Pool(1) as pool:
            pool.submit("long", lambda: time.sleep(3.0))
            pool.submit("never", lambda: None)
            time.sleep(0.1)
            raise RuntimeError("stop")
    assert time.perf_counter() - t0 < 2.0
    assert "never" not in pool.stats


def test_no_workers_no_jobs():
    with ahead.Pool(0) as pool:
        pool.submit("f", lambda: 1 / 0)
        assert "f" not in pool and pool.wait("f", missing_ok=True) is None
    assert pool.stats == {}


@pytest.mark.parametrize("cores,workers", [(None, 0), (1, 0), (2, 0), (4, 1), (16, 7),
                                           (64, 8)])
def test_default_workers_leave_the_main_thread_cores(monkeypatch, cores, workers):
    monkeypatch.setattr(ahead.os, "cpu_count", lambda: cores)
    assert ahead.default_workers() == workers


def test_pool_errors_reach_the_caller():
    with pytest.raises(ValueError, match="workers"):
        ahead.Pool(-1)
    with ahead.Pool(1) as pool:
        pool.submit("bad", lambda: 1 / 0)
        with pytest.raises(ValueError, match="already submitted"):
            pool.submit("bad", lambda: None)
        with pytest.raises(ZeroDivisionError):
            pool.wait("bad")
        with pytest.raises(KeyError, match="no job named 'other'"):
            pool.wait("other")
        assert pool.wait("other", missing_ok=True) is None
        pool.submit_all({"none": None, "one": lambda: None})
        assert "none" not in pool and pool.wait("one").compile.programs == 0


def test_training_compiled_ahead_leaves_train_seeds_nothing_to_compile():
    # members with their own data, a noise std passed as an argument, two chunk lengths (2, 1)
    x = np.random.default_rng(0).normal(size=(2, 2, 5, 3)).astype(np.float32) * 0.3
    cfg = M.ModelConfig(model="noise_rnn", input_dim=3, joint_dim=1, hidden=4,
                        hidden_noise_std=0.2)
    tcfg = T.TrainConfig(epochs=3)
    assert multiseed.chunks(3, 2) == [(0, 2), (2, 1)]
    assert multiseed.chunks(4, 2) == [(0, 2), (2, 2)] and multiseed.chunks(0, 5) == []
    with pytest.raises(ValueError, match="ckpt_every"):
        multiseed.chunks(3, 0)
    lowered = multiseed.lower_training(jax.ShapeDtypeStruct(x.shape, x.dtype), cfg, tcfg,
                                       [0, 1], 2)
    assert len(lowered) == 2
    with ahead.Pool(1) as pool:
        pool.submit("noise_rnn", lambda: [low.compile() for low in lowered])
        assert pool.wait("noise_rnn").compile.names == ["jit(train_chunk)"] * 2
    with compile_time.measure() as c:
        _, _, history = multiseed.train_seeds(x, cfg, tcfg, [0, 1], 2)
    assert "jit(train_chunk)" not in c.names and len(history) == 3


def test_init_job_leaves_train_the_initialisation_compiled(tmp_path):
    from experiments import reproduce
    # a hidden size of its own: no other test in this process has run these shapes eagerly
    labels = ("rnn", "srnn", "fsrnn n=1", "noise_rnn matched",
              "srnn + foresight at evaluation")
    cfg = dataclasses.replace(reproduce.TINY, model=dataclasses.replace(
        reproduce.TINY.model, hidden=11), variants=tuple(
        v for v in study.VARIANTS if v.label in labels))
    work = workdir.Work(str(tmp_path), cfg, [], progress=False)
    norm = JointNormalizer.from_bounds(-np.ones(2), np.ones(2))
    with ahead.Pool(1) as pool:
        pool.submit("init", study.init_job(work, norm))
        assert "jit(_uniform)" in pool.wait("init").compile.names
    # what study.train initialises, on features of the planned shape
    feats = study.planned_features(cfg, norm)
    _, seeds = study.members(cfg)
    seeds = [int(s) for s in seeds]
    fit = {"fsrnn n=1": {"noise_std": np.asarray([0.3])}}
    for v in cfg.variants:
        if v.params_of is None:
            mcfg = study.variant_config(cfg, v, feats, fit)
            with compile_time.measure() as c:
                multiseed.train_keys(seeds)
                multiseed.init_states(mcfg, cfg.train, seeds)
            assert c.programs == 0, (v.label, c.names)


def _features(n=2, t=5, d=3):
    return pipeline.Features(np.zeros((n, t, d), np.float32), np.zeros(n, np.int32), None, None,
                             JointNormalizer.from_bounds(-np.ones(1), np.ones(1)), [])


def test_training_jobs_compile_what_the_study_trains(tmp_path):
    from experiments import reproduce
    labels = ("rnn", "noise_rnn", "srnn", "fsrnn n=1", "noise_rnn matched",
              "srnn + foresight at evaluation")
    cfg = dataclasses.replace(reproduce.TINY, variants=tuple(
        v for v in study.VARIANTS if v.label in labels))
    work = workdir.Work(str(tmp_path), cfg, [], progress=False)
    feats = [_features()] * cfg.demo_sets
    jobs = study.training_jobs(work, feats)
    # the matched noise_rnn runs noise_rnn's programs; the evaluation-only variant trains none
    assert list(jobs) == ["rnn", "noise_rnn", "srnn", "fsrnn n=1"]
    with ahead.Pool(1) as pool:
        pool.submit("noise_rnn", jobs["noise_rnn"])
        assert pool.wait("noise_rnn").compile.names == ["jit(train_chunk)"]
    # what study.train runs for noise_rnn and for the matched one, at its measured std
    set_index, seeds = study.members(cfg)
    xs = pipeline.member_inputs(feats, set_index)
    fit = {"fsrnn n=1": {"noise_std": np.asarray([0.31, 0.29, 0.3, 0.3])}}
    for label in ("noise_rnn", "noise_rnn matched"):
        v = next(v for v in cfg.variants if v.label == label)
        mcfg = study.variant_config(cfg, v, feats[0], fit)
        with compile_time.measure() as c:
            pipeline.train_models(xs, mcfg, cfg.train, [int(s) for s in seeds], cfg.ckpt_every)
        assert "jit(train_chunk)" not in c.names, label


def test_cae_job_leaves_the_cae_phase_nothing_to_compile(tmp_path):
    from experiments import reproduce
    # a CAE of its own: no other test in this process has compiled its programs
    cfg = dataclasses.replace(reproduce.TINY, cae=dataclasses.replace(reproduce.TINY.cae,
                                                                      feature_dim=3))
    work = workdir.Work(str(tmp_path), cfg, [], progress=False)
    norm = JointNormalizer.from_bounds(-np.ones(2), np.ones(2))
    with ahead.Pool(1) as pool:
        pool.submit("cae", study.cae_job(work, norm))
        names = pool.wait("cae").compile.names
    assert {"jit(init_params)", "jit(train_step)", "jit(encode)"} <= set(names), names
    # demos of the planned shape: per_type per type, door.demo_steps frames each
    n, t, s = cfg.per_type * 3, cfg.door.demo_steps, cfg.door.image_size
    rng = np.random.default_rng(0)
    demos = [{"images": rng.integers(0, 256, (n, t, s, s, 3), np.uint8),
              "joints": rng.uniform(-1, 1, (n, t, 2)).astype(np.float32),
              "door_type": np.repeat(np.arange(3), cfg.per_type)}] * cfg.demo_sets
    with compile_time.measure() as c:
        feats = study.features(work, demos, norm)
    assert c.programs == 0, c.names
    # and they are the features make_features gives (that the job changes no result, the tiny
    # study run with and without jobs: docs/performance_log.md, entry 34)
    ref = pipeline.make_features(demos[0]["images"], demos[0]["joints"], demos[0]["door_type"],
                                 norm, cfg.cae, cfg.cae_train)
    tolerances.assert_retrained_equal(feats[0].x, ref.x)
    # every set's CAE saved: nothing left to compile; nor in a world without a camera
    assert study.cae_job(work, norm) is None
    assert study.cae_job(workdir.Work(str(tmp_path / "j"), reproduce.JUNCTION_QUICK, [],
                                      progress=False), norm) is None


def test_analysis_job_leaves_the_analysis_its_large_programs_compiled():
    from experiments import reproduce
    from fsrnn_jax import mechanism
    # the junction world (no camera); a model size of its own: no other test in this process
    # has compiled these programs
    cfg = dataclasses.replace(reproduce.JUNCTION_QUICK, model=dataclasses.replace(
        reproduce.JUNCTION_QUICK.model, hidden=12))
    world = reproduce.JUNCTION_SPEC
    norm = JointNormalizer.from_bounds(-np.ones(4), np.ones(4))
    jobs = mechanism.compile_jobs(cfg, norm, world)
    trained = [v for v in cfg.variants if v.params_of is None]
    searched = [v for v in cfg.variants if v.model == "fsrnn"]
    # one job per program: the matched noise_rnn runs noise_rnn's prediction, and the srnn
    # with the foresight at evaluation fsrnn's search (the same config)
    assert sorted(jobs) == sorted([f"analysis: predict {v.label}" for v in trained
                                   if v.noise_of is None]
                                  + [f"analysis: search {v.label}" for v in searched
                                     if v.params_of is None])
    with ahead.Pool(2) as pool:
        pool.submit_all(jobs)
        for name in jobs:
            assert pool.wait(name).compile.names == [
                "jit(_predict)" if "predict" in name else "jit(search_on_demos)"], name
    # the analysis's calls, on data of the planned shape and a matched std measured later
    x = np.zeros(study.demo_shape(cfg, world) + (4,), np.float32)
    feats = pipeline.Features(x, np.zeros(len(x), np.int32), None, None, norm, [])
    fit = {v.noise_of: {"noise_std": np.asarray([0.3, 0.2])} for v in cfg.variants
           if v.noise_of}
    with compile_time.measure() as c:
        for v in trained + searched:
            mcfg = study.variant_config(cfg, v, feats, fit)
            p = M.init_params(jax.random.PRNGKey(1), study.variant_config(
                cfg, next(u for u in cfg.variants if u.label == (v.params_of or v.label)),
                feats, fit))
            if v.params_of is None:
                mechanism.open_loop(p, mcfg, x)
            if v.model == "fsrnn":
                mechanism.search_on_demos(p, mcfg, x, jax.random.PRNGKey(3))
    assert not {"jit(_predict)", "jit(search_on_demos)"} & set(c.names), c.names
