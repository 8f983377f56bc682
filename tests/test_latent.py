"""Episodes from a latent vector of standard normals (asal_batch.latent).

The rare-event methods propose and perturb whole episodes through one vector
``u ~ N(0, I)``; the keyed sampler is its special case, bit for bit. Only the
sampler is jitted here (the approach and grasp are not needed to check draws),
with the configuration traced so that every configuration shares one compile.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asal_batch import constants as C
from asal_batch import latent as L
from asal_batch.episode import (EpisodeConfig, EpisodeParams, episode_key, episode_keys, latent_batch,
                                sample_batch, sample_batch_from_latent, sample_episode_from_latent)

IN = C.INCH
#: Fields every latent vector leaves alone (bookkeeping, the key of the noise not in u, constants).
NOT_DRAWN = ("install", "episode", "key", "intensity_scale", "shadow_scale")


@pytest.fixture(scope="module")
def table(runner):
    """Four installs of the packaged truss, the two-receptacle one of most strut
    influence among them (the sampler reads one row; all 102 struts stay)."""
    infl = np.abs(runner.table_np.influence).sum(axis=(1, 2, 3)) * runner.table_np.has_rec.all(axis=1)
    rows = np.array(sorted({0, 1, 2, int(np.argmax(infl))}))
    return jax.tree.map(lambda x: jnp.asarray(x)[rows], runner.table_np), int(np.nonzero(rows == np.argmax(infl))[0][0])


#: Seeded batch of the sampler tests (one batch shape: one compile of each sampler).
SEED, POINT, N = 5, 2, 64
#: A default configuration and one where lamps fail and laminated masks come loose.
CONFIGS = (EpisodeConfig(), EpisodeConfig(target_mask="laminated", mask_misalign_prob=0.4, lamp_failure_prob=0.3))


@pytest.fixture(scope="module")
def samplers():
    """The jitted samplers, configuration traced (Knobs), so every configuration shares a compile."""
    return {
        "keyed": jax.jit(lambda kn, t, s, pt, i, e: sample_batch(kn, t, s, pt, i, e)),
        # sample_episode_from_latent(latent_from_key(key), key) of each key in one jit, as
        # sample_episode runs, and the latent vectors (latent_batch) it went through.
        "via_latent": jax.jit(lambda kn, t, s, pt, i, e: (
            sample_batch_from_latent(kn, t, latent_batch(t, s, pt, e), episode_keys(s, pt, e), i, e),
            latent_batch(t, s, pt, e))),
        "keys": jax.jit(episode_keys),
        "from_latent": jax.jit(lambda kn, t, u, k, i, e: sample_batch_from_latent(kn, t, u, k, i, e)),
    }


@pytest.fixture(scope="module")
def seeded(table, samplers):
    """Per configuration: the keyed batch (sample_batch: sample_episode of each key), the
    latent route in the same jit, the batch's latent vectors (latent_batch) and the
    batch sampled back from them in a second jit (sample_batch_from_latent, the runner's route)."""
    tab, row = table
    inst = np.full(N, row, np.int32)
    eps = np.arange(N, dtype=np.int32)
    keys = samplers["keys"](SEED, POINT, eps)
    out = []
    for cfg in CONFIGS:
        keyed = samplers["keyed"](cfg.knobs(), tab, SEED, POINT, inst, eps)
        via, u = samplers["via_latent"](cfg.knobs(), tab, SEED, POINT, inst, eps)
        back = samplers["from_latent"](cfg.knobs(), tab, u, keys, inst, eps)
        out.append((cfg, keyed, via, u, back))
    return out


def test_layout_dimension_is_the_vector_latent_from_key_returns(table, seeded):
    """The packaged truss: 102 struts, LATENT_DIM = 296, what latent_from_key draws."""
    tab, _ = table
    n = tab.influence.shape[-1]
    assert n == C.N_STRUTS and L.LATENT_DIM == L.latent_dim(n) == 296
    assert sum(b.size for b in L.layout(n)) == L.LATENT_DIM
    u = seeded[0][3]
    assert u.shape == (N, L.LATENT_DIM) and u.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(u)))
    assert L.latent_dim(7) == L.FIXED_DIM + 7  # only strut_length depends on the truss


def test_layout_table_names_every_coordinate_once():
    """One row per coordinate, in order; names unique; block() slices exactly its rows."""
    for n in (C.N_STRUTS, 3):
        df = L.layout_table(n)
        d = L.latent_dim(n)
        assert len(df) == d and list(df["index"]) == list(range(d))
        assert df["name"].is_unique and list(df["name"]) == L.latent_names(n)
        assert not df.duplicated(["block", "i"]).any()
        assert list(dict.fromkeys(df["block"])) == list(L.block_names())
        assert set(df["kind"]) == {"normal", "uniform"} and df["drives"].str.len().min() > 0
        u = np.arange(d, dtype=np.float32)
        for b in L.layout(n):
            rows = df.index[df["block"] == b.name].to_numpy()
            assert len(rows) == b.size and df.loc[rows, "component"].is_unique
            for arr in (u, jnp.asarray(u)):  # numpy and JAX alike
                blk = np.asarray(L.block(arr, b.name))
                assert blk.shape == b.shape and np.array_equal(blk.ravel(), rows)
        both = np.stack([u, -u])
        assert L.block(both, "strut_length").shape == (2, n)
    with pytest.raises(KeyError, match="no latent block"):
        L.block(u, "nonsense")


def test_latent_frame_names_its_columns():
    u = np.random.default_rng(0).standard_normal((5, L.LATENT_DIM))
    df = L.latent_frame(u)
    assert df.shape == (5, L.LATENT_DIM) and list(df.columns) == L.latent_names(C.N_STRUTS)
    assert df.columns[0] == "u_receptacle_misalign_0" and df.columns[-1] == f"u_strut_length_{C.N_STRUTS - 1}"
    assert np.array_equal(df.to_numpy(), u)
    assert np.array_equal(df.filter(like="u_robot_bias_rot_").to_numpy(), L.block(u, "robot_bias_rot"))
    with pytest.raises(ValueError, match="do not fit"):
        L.latent_frame(u[:, :-1], C.N_STRUTS)


def test_every_float32_uniform_round_trips_exactly():
    """All 2**23 values jax.random.uniform can draw come back bit for bit through
    Phi(Phi^-1(x)), 0 included; the latent coordinates stay finite (|u| < 9)."""
    x = jnp.arange(2 ** 23, dtype=jnp.int32).astype(jnp.float32) * jnp.float32(2.0 ** -23)
    u = jax.jit(L.normal_from_uniform)(x)
    back = np.asarray(jax.jit(L.uniform_from_normal)(u))
    assert np.array_equal(back.view(np.uint32), np.asarray(x).view(np.uint32))
    assert float(jnp.max(jnp.abs(u))) < 9.0
    ends = np.asarray(L.uniform_from_normal(jnp.array([-jnp.inf, -40.0, 0.0, 40.0, jnp.inf])))
    assert list(ends) == [0.0, 0.0, 0.5, 1.0, 1.0]


def test_phi_is_continuous_in_the_lower_tail():
    """Seeded 1e5 draws: Phi(u) against float64 within 1.2e-5 relative below 0.5, down to 1e-12
    (a rare-event method resolves small decision probabilities through u)."""
    from scipy import stats

    u = np.random.default_rng(1).uniform(-7.0, 0.0, 100_000).astype(np.float32)
    p = np.asarray(L.uniform_from_normal(u), float)
    exact = stats.norm.cdf(u.astype(float))
    assert np.max(np.abs(p - exact) / exact) < 1.2e-5


def test_sample_episode_is_the_latent_sampler_at_the_keys_u(seeded):
    """sample_episode = sample_episode_from_latent(latent_from_key(key), key), leaf by leaf
    and bit for bit, for a default and a lamp/mask configuration."""
    for cfg, keyed, via, _, _ in seeded:
        for name, a, b in zip(EpisodeParams._fields, keyed, via):
            assert np.array_equal(np.asarray(a), np.asarray(b)), (name, cfg)


def test_runner_route_through_a_stored_u_agrees_to_float32_rounding(table, seeded):
    """latent_batch's u, passed to sample_batch_from_latent in a second jit: the decisions
    and the uniform draws are bit for bit those of sample_batch, the scaled normals
    within float32 rounding (XLA fuses a keyed draw with its sigma differently from a
    stored u: 1-2 ulp, <= 4e-9 m here)."""
    for cfg, keyed, _, _, back in seeded:
        for name, a, b in zip(EpisodeParams._fields, keyed, back):
            a, b = np.asarray(a), np.asarray(b)
            if name in ("install", "episode", "key", "lamps", "mask_misaligned", "operator_u", "robot_field_phase"):
                assert np.array_equal(a, b), (name, cfg)
            else:
                np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-8, err_msg=name)
    tab, row = table
    cfg, _, _, u, _ = seeded[1]
    with pytest.raises(ValueError, match="does not fit"):
        sample_episode_from_latent(cfg.knobs(), tab, u[0, :-1], episode_key(0, 0, 0), row, 0)


def test_seeded_draws_are_the_ones_jax_random_draws(seeded):
    """The uniform-driven parameters are still the keyed jax.random draws, exactly (the
    latent round trip does not move a seed's episodes)."""
    cfg, keyed, _, _, _ = seeded[1]
    for e in range(0, N, 7):
        key = episode_key(SEED, POINT, e)
        phase = jax.random.uniform(jax.random.fold_in(key, 1832), (C.ROBOT_FIELD_FEATURES,), maxval=2 * jnp.pi)
        assert np.array_equal(np.asarray(keyed.robot_field_phase[e]), np.asarray(phase))
        op = jax.random.uniform(jax.random.fold_in(key, 101), (8,))
        assert np.array_equal(np.asarray(keyed.operator_u[e]), np.asarray(op))
        lamps = jax.random.uniform(jax.random.fold_in(key, 0x6C616D70), (2, C.LIGHTS_PER_HOUSING))
        assert np.array_equal(np.asarray(keyed.lamps[e]) > 0.5, np.asarray(lamps >= cfg.lamp_failure_prob))


def test_standard_normal_u_gives_the_configured_sigmas(table, samplers):
    """Seeded u ~ N(0, I), 3000 episodes: every normal block's spread is its sigma within
    5 % (the standard error of a std of >= 6000 values is 0.9 %), the uniforms' rates
    and means within 5 standard errors."""
    tab, row = table
    n = 3000
    cfg = EpisodeConfig(lamp_failure_prob=0.3, target_mask="laminated", mask_misalign_prob=0.2)
    u = np.random.default_rng(7).standard_normal((n, L.LATENT_DIM)).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    p = jax.tree.map(np.asarray, samplers["from_latent"](cfg.knobs(), tab, u, keys, np.full(n, row, np.int32),
                                                        np.arange(n, dtype=np.int32)))
    deg = np.deg2rad
    spreads = {
        "robot_bias xyz": (p.robot_bias[:, :3], cfg.robot_bias_sigma),
        "robot_bias rot": (p.robot_bias[:, 3:], deg(cfg.robot_bias_rot_sigma_deg)),
        "vap_error xyz": (p.vap_error[:, :3], cfg.vap_arrival_sigma),
        "vap_error rot": (p.vap_error[:, 3:], deg(cfg.vap_arrival_rot_sigma_deg)),
        "cam_mount xyz": (p.cam_mount[..., :3], cfg.camera_mount_sigma),
        "cam_mount rot": (p.cam_mount[..., 3:], deg(cfg.camera_mount_rot_sigma_deg)),
        "axis_tilt": (p.axis_tilt, deg(cfg.receptacle_axis_sigma_deg)),
        "dot_offsets": (p.dot_offsets, cfg.dot_position_sigma_in * IN),
        "robot_field_amp": (p.robot_field_amp, cfg.robot_field_sigma),
        "robot_field_freq": (p.robot_field_freq, 1.0 / cfg.robot_field_length),
        "log ee_roll_stiffness": (np.log(p.ee_roll_stiffness / cfg.ee_roll_stiffness), cfg.ee_roll_stiffness_spread),
    }
    for name, (v, sigma) in spreads.items():
        assert abs(np.std(v) / sigma - 1.0) < 0.05, name
    # The offsets are the linear map of their blocks: gravity + influence @ strut errors + misalignment + base.
    blk = {b: L.block(u, b) for b in ("strut_length", "receptacle_misalign", "base_position")}
    t = jax.tree.map(np.asarray, tab)
    want = (cfg.gravity_scale * t.grav[row] + np.einsum("sij,nj->nsi", t.influence[row],
                                                        cfg.strut_length_sigma * blk["strut_length"])
            + cfg.receptacle_misalign_sigma * blk["receptacle_misalign"]
            + cfg.base_position_sigma * blk["base_position"][:, None, :])
    assert np.allclose(p.groove_offset, np.where(t.has_rec[row][:, None], want, 0.0), rtol=1e-5, atol=1e-9)
    se = np.sqrt(0.3 * 0.7 / (n * 2 * C.LIGHTS_PER_HOUSING))
    assert abs((p.lamps < 0.5).mean() - 0.3) < 5 * se
    assert abs(p.mask_misaligned[:, t.has_rec[row]].mean() - 0.2) < 5 * np.sqrt(0.2 * 0.8 / (2 * n))
    assert abs(p.operator_u.mean() - 0.5) < 5 * np.sqrt(1 / 12 / (8 * n))
    assert abs(p.robot_field_phase.mean() / (2 * np.pi) - 0.5) < 5 * np.sqrt(1 / 12 / (16 * n))
    size = np.linalg.norm(p.mask_shift[p.mask_misaligned], axis=-1) / (cfg.mask_misalign_in * IN)
    assert size.min() >= 1 - C.MASK_MISALIGN_SPREAD - 1e-6 and size.max() <= 1 + C.MASK_MISALIGN_SPREAD + 1e-6


def test_perturbing_one_block_changes_only_what_it_drives(table, samplers):
    """Each block in turn: normal blocks redrawn, uniform blocks negated (Phi crosses the
    configured 0.5 and 1.0 probabilities, so every decision flips): exactly the
    EpisodeParams fields the layout says the block drives change."""
    tab, row = table
    cfg = EpisodeConfig(lamp_failure_prob=0.5, target_mask="laminated", mask_misalign_prob=0.5)
    rng = np.random.default_rng(11)
    u0 = rng.standard_normal(L.LATENT_DIM).astype(np.float32)
    us, names = [u0], []
    for b in L.layout(C.N_STRUTS):
        u = u0.copy()
        start = int(L.layout_table(C.N_STRUTS).query("block == @b.name")["index"].min())
        sl = slice(start, start + b.size)
        u[sl] = -u0[sl] if b.kind == "uniform" else rng.standard_normal(b.size)
        us.append(u)
        names.append(b)
    n = len(us)
    key = jax.random.PRNGKey(4)
    p = jax.tree.map(np.asarray, samplers["from_latent"](
        cfg.knobs(), tab, np.stack(us), jnp.tile(key[None], (n, 1)), np.full(n, row, np.int32), np.zeros(n, np.int32)))
    # The size and direction of a shift only show on a loose mask: a second run with every mask loose.
    p1 = jax.tree.map(np.asarray, samplers["from_latent"](
        cfg.replace(mask_misalign_prob=1.0).knobs(), tab, np.stack(us), jnp.tile(key[None], (n, 1)),
        np.full(n, row, np.int32), np.zeros(n, np.int32)))
    for j, b in enumerate(names, start=1):
        q = p1 if b.name in ("mask_size", "mask_direction") else p
        changed = {f for f in EpisodeParams._fields
                   if not np.array_equal(getattr(q, f)[j], getattr(q, f)[0])}
        assert changed == {f.strip() for f in b.field.split(",")}, b.name
        assert not changed & set(NOT_DRAWN), b.name
