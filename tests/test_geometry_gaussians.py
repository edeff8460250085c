import numpy as np

from pipeline.geometry import transforms as X
from pipeline.geometry.gaussians import Gaussians, eval_sh, rgb_to_sh_dc, rotate_sh, sh_dc_to_rgb, transform_gaussians


def random_T(rng):
    return X.affine_from_rts(X.euler_zyx(*rng.uniform(-3, 3, 3)), rng.normal(size=3), rng.uniform(0.3, 3, 3))


def one_gaussian(rng, degree=0):
    K = (degree + 1) ** 2 - 1
    q = rng.normal(size=(1, 4))
    return Gaussians(
        means=rng.normal(size=(1, 3)),
        log_scales=np.log(rng.uniform(0.05, 0.5, (1, 3))),
        quats=q / np.linalg.norm(q),
        opacity_logits=np.zeros(1),
        sh_dc=rng.normal(size=(1, 3)),
        sh_rest=rng.normal(size=(1, K, 3)),
    )


def test_transformed_covariance_matches_pushed_samples():
    rng = np.random.default_rng(0)
    g = one_gaussian(rng)
    T = random_T(rng)
    cov = g.covariances()[0]
    samples = rng.multivariate_normal(g.means[0], cov, size=200_000)
    pushed = X.transform_points(T, samples)
    g2 = transform_gaussians(g, T)
    assert np.allclose(pushed.mean(0), g2.means[0], atol=0.02 * np.sqrt(np.trace(g2.covariances()[0])))
    emp = np.cov(pushed.T)
    ana = g2.covariances()[0]
    assert np.abs(emp - ana).max() < 0.02 * np.abs(ana).max()
    # analytic identity A Sigma A^T, and a proper unit quaternion
    A = T[:3, :3]
    assert np.allclose(ana, A @ cov @ A.T, rtol=1e-9, atol=1e-12)
    assert np.allclose(np.linalg.norm(g2.quats, axis=1), 1.0)
    assert np.array_equal(g2.opacity_logits, g.opacity_logits) and np.array_equal(g2.sh_dc, g.sh_dc)


def test_batch_transform_many():
    rng = np.random.default_rng(1)
    n = 1000
    q = rng.normal(size=(n, 4))
    g = Gaussians(
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 3)) * 0.3 - 2,
        q / np.linalg.norm(q, axis=1)[:, None],
        rng.normal(size=n),
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 15, 3)),
    )
    T = random_T(rng)
    g2 = transform_gaussians(g, T)
    A = T[:3, :3]
    assert np.allclose(g2.covariances(), A @ g.covariances() @ A.T, rtol=1e-8, atol=1e-14)


def test_sh_rotation_equivariance_all_degrees():
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for degree in (1, 2, 3):
        K = (degree + 1) ** 2 - 1
        dc = rng.normal(size=(500, 3))
        rest = rng.normal(size=(500, K, 3))
        R = X.euler_zyx(*rng.uniform(-3, 3, 3))
        rotated = rotate_sh(rest, R)
        before = eval_sh(dc, rest, dirs)
        after = eval_sh(dc, rotated, dirs @ R.T)
        assert np.abs(before - after).max() < 1e-6, degree


def test_sh_follows_gaussian_under_affine_T():
    rng = np.random.default_rng(3)
    g = one_gaussian(rng, degree=3)
    T = random_T(rng)
    g2 = transform_gaussians(g, T)
    R = X.polar_rotation(T[:3, :3])
    d = np.array([[0.3, -0.5, 0.8]]) / np.linalg.norm([0.3, -0.5, 0.8])
    assert np.allclose(eval_sh(g.sh_dc, g.sh_rest, d), eval_sh(g2.sh_dc, g2.sh_rest, d @ R.T), atol=1e-9)


def test_dc_colour_round_trip():
    rgb = np.array([[0.0, 0.5, 1.0]])
    assert np.allclose(sh_dc_to_rgb(rgb_to_sh_dc(rgb)), rgb)
    assert np.allclose(eval_sh(rgb_to_sh_dc(rgb), None, np.array([[0, 0, 1.0]])), rgb)


def test_similarity_fast_path_matches_general_decomposition():
    rng = np.random.default_rng(5)
    n = 200
    q = rng.normal(size=(n, 4))
    g = Gaussians(
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 3)) * 0.3 - 2,
        q / np.linalg.norm(q, axis=1)[:, None],
        rng.normal(size=n),
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 8, 3)),
    )
    T = X.affine_from_rts(X.euler_zyx(0.3, -1.0, 2.0), rng.normal(size=3), 1.7)  # uniform scale
    g2 = transform_gaussians(g, T)
    A = T[:3, :3]
    assert np.allclose(g2.covariances(), A @ g.covariances() @ A.T, rtol=1e-9, atol=1e-14)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = A / 1.7
    assert np.allclose(eval_sh(g.sh_dc, g.sh_rest, d), eval_sh(g2.sh_dc, g2.sh_rest, d @ R.T), atol=1e-9)
