"""The compact reference index: PCA (scikit-learn, fitted on the references only) +
float16, faiss product quantization; closed-form checks against the exact index."""
import numpy as np
import pytest

from carttrack.data import load_dataset
from carttrack.features import FeatureStore
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.retrieval import (CompactIndex, IndexSpec, RetrievalIndex, RetrievalLocalizer, fit_pca,
                                            temporal_constraint)
from conftest import FakeExtractor


def _exact(n=300, d=64, rank=None, seed=0):
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, d if rank is None else rank)).astype(np.float32)
    if rank is not None:
        f = f @ rng.normal(size=(rank, d)).astype(np.float32)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    return RetrievalIndex(f, np.c_[np.arange(n, dtype=float), np.zeros(n)], np.zeros(n),
                          [str(i) for i in range(n)], np.zeros(n, int))


@pytest.mark.parametrize("name,pca,pq", [("exact", None, None), ("f16", None, None), ("pca256-f16", 256, None),
                                         ("pq64", None, 64), ("pca128-pq16", 128, 16), ("sq6", None, None)])
def test_spec_names(name, pca, pq):
    s = IndexSpec(name)
    assert (s.pca_dim, s.pq_m, s.exact) == (pca, pq, name == "exact")
    assert s.sq_bits == (6 if name == "sq6" else None)


@pytest.mark.parametrize("bad", ["", "pca", "pca0-f16", "pca256", "f32", "pq", "pca256-f16-x", "sq5", "sq"])
def test_bad_spec_rejected(bad):
    with pytest.raises(ValueError, match="index"):
        IndexSpec(bad)


def test_pca_of_low_rank_data_reproduces_exact_similarities():
    # references in a 20-D subspace: PCA to 32 dimensions loses nothing but float16 rounding
    ex = _exact(rank=20)
    q = _exact(n=40, rank=20, seed=1).features  # a different sample (the PCA never sees it)
    ci = CompactIndex.from_exact(ex, IndexSpec("pca32-f16"))
    assert ci.features.dtype == np.float16 and ci.features.shape == (300, 32)
    np.testing.assert_allclose(ci.similarity(q @ np.eye(64, dtype=np.float32)), ex.similarity(q), atol=5e-3)


def test_pca_keeps_the_ranking_of_clear_matches_and_shrinks():
    ex = _exact(n=400, d=128)
    rng = np.random.default_rng(5)
    q = ex.features[::10] + 0.05 * rng.normal(size=(40, 128)).astype(np.float32)
    ci = CompactIndex.from_exact(ex, IndexSpec("pca96-f16"))
    i_ex, _ = ex.top_k(q, 1)
    i_c, s_c = ci.top_k(q, 1)
    assert (i_c == i_ex).mean() >= 0.95 and np.all(i_ex[:, 0] == np.arange(0, 400, 10))
    assert ci.nbytes < 0.6 * ex.nbytes
    # bytes: codes (float16) + poses + the PCA (float32 mean, float16 components)
    assert ci.nbytes == 400 * (96 * 2 + 24) + 128 * 4 + 96 * 128 * 2


def test_pca_is_fitted_on_the_references_only_and_cached(tmp_path, monkeypatch):
    ex = _exact(n=200, d=48)
    mean, comps = fit_pca(ex.features, 16, cache_dir=tmp_path)
    np.testing.assert_allclose(mean, ex.features.mean(0), atol=1e-6)
    assert comps.shape == (16, 48) and comps.dtype == np.float16
    files = list((tmp_path / "models" / "index").glob("pca-*.npz"))
    assert len(files) == 1
    import sklearn.decomposition

    class NoFit:
        def __init__(self, *a, **k):
            raise AssertionError("refitted although cached")
    monkeypatch.setattr(sklearn.decomposition, "PCA", NoFit)
    m2, c2 = fit_pca(ex.features, 16, cache_dir=tmp_path)
    np.testing.assert_array_equal(c2, comps)
    with pytest.raises(AssertionError, match="refitted"):   # other references: other key, a new fit
        fit_pca(ex.features[:150], 16, cache_dir=tmp_path)


def test_product_quantization_through_faiss():
    pytest.importorskip("faiss")
    ex = _exact(n=512, d=64)
    ci = CompactIndex.from_exact(ex, IndexSpec("pq16"))
    assert ci.features.dtype == np.uint8 and ci.features.shape == (512, 16)
    i, s = ci.top_k(ex.features[:50], 1)
    assert (i[:, 0] == np.arange(50)).mean() >= 0.9
    # scores are the similarities to the reconstructed references (cosines on the exact scale)
    assert np.all(np.abs(s - 1.0) < 0.3)
    with pytest.raises(ValueError, match="split"):
        CompactIndex.from_exact(ex, IndexSpec("pq7"))


@pytest.mark.parametrize("bits,tol", [(8, 0.01), (6, 0.03), (4, 0.12)])
def test_scalar_quantization_through_faiss(bits, tol):
    pytest.importorskip("faiss")
    ex = _exact(n=300, d=64)
    ci = CompactIndex.from_exact(ex, IndexSpec(f"sq{bits}"))
    assert ci.features.dtype == np.uint8 and ci.features.shape == (300, 64 * bits // 8)
    # per reference: codes + pose; fixed: faiss's per-dimension ranges (2 x 64 float32)
    assert ci.nbytes == 300 * (64 * bits // 8 + 24) + 2 * 64 * 4
    q = _exact(n=20, d=64, seed=2).features
    np.testing.assert_allclose(ci.similarity(q), ex.similarity(q), atol=tol)
    i, _ = ci.top_k(ex.features[:40], 1)
    assert np.all(i[:, 0] == np.arange(40))


def test_temporal_constraint_on_compact_index():
    ex = _exact(n=100, d=32)
    ci = CompactIndex.from_exact(ex, IndexSpec("sq6"))
    q = ex.features[[10, 12, 11]]
    a = temporal_constraint(ex, q, ["a", "b", "c"], np.arange(3.0), 4.0, 2)
    b = temporal_constraint(ci, q, ["a", "b", "c"], np.arange(3.0), 4.0, 2)
    np.testing.assert_array_equal(a.ref_index[:, 0], b.ref_index[:, 0])


def test_localizer_index_option(tmp_path, tiny_dataset):
    ds = load_dataset(tiny_dataset)
    refs = [ds.video(1), ds.video(2)]
    store = FeatureStore(FakeExtractor(), tmp_path / "cache")
    exact = RetrievalLocalizer(store, k=3, index="exact").fit(refs)
    comp = RetrievalLocalizer(store, k=3, index="pca16-f16").fit(refs)
    assert type(exact.index) is RetrievalIndex and isinstance(comp.index, CompactIndex)
    me, mc = exact.localize(ds.video(0)), comp.localize(ds.video(0))
    # videos 1 and 2 repeat the same image at each frame (tiny_dataset): the two indexes may break
    # that exact tie apart (by the last bit of a product), so they must agree on the frame, not the video
    n1 = len(refs[0])
    np.testing.assert_array_equal(me.ref_index[:, 0] % n1, mc.ref_index[:, 0] % n1)
    assert mc.source == me.source + "/pca16-f16+rescore10"
    assert RetrievalLocalizer(store, k=3, index="pca16-f16", rescore=0).source == me.source + "/pca16-f16"
    with pytest.raises(ValueError, match="unknown index"):
        make_localizer("cnn", tmp_path, index="pca-big")
    with pytest.raises(ValueError, match="only the options"):
        make_localizer("cnn", tmp_path, colour="red")


@pytest.mark.parametrize("spec", ["exact", "sq6", "pca16-f16"])
def test_top_k_is_the_same_whatever_the_threads(spec, monkeypatch):
    """RetrievalIndex.top_k gives the same candidates and scores on one thread or two: each
    chunk's products run on one BLAS thread (a threaded sgemm may round otherwise, and
    near-ties at the cut would then follow the core count)."""
    import carttrack.localizers.retrieval as retrieval
    rng = np.random.default_rng(7)
    ref = rng.normal(size=(3000, 64)).astype(np.float32)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    q = (ref[rng.integers(0, 3000, 700)] + 0.3 * rng.normal(size=(700, 64))).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    exact = RetrievalIndex(ref, rng.normal(size=(3000, 2)), rng.uniform(-3, 3, 3000), [f"r{i}" for i in range(3000)],
                           np.zeros(3000, int))
    index = exact if spec == "exact" else CompactIndex.from_exact(exact, IndexSpec(spec)).with_exact(
        retrieval.ExactRows([ref]))
    for chunk in (512, 97):  # (a chunk's size may move a product's last bit: it is fixed per call)
        monkeypatch.setattr(retrieval, "TOP_K_THREADS", 1)
        one = index.top_k(q, 10, chunk=chunk)
        monkeypatch.setattr(retrieval, "TOP_K_THREADS", 2)
        two = index.top_k(q, 10, chunk=chunk)
        assert np.array_equal(one[0], two[0]) and np.array_equal(one[1], two[1]), chunk
    if spec != "pca16-f16":  # (16 of 64 random dimensions keep little)
        best = np.argsort(-(q @ ref.T), axis=1, kind="stable")[:, 0]
        assert np.mean(one[0][:, 0] == best) > 0.95  # and it is a search
