"""Regressor rows of eval / sweep: seed 0's motion transfer read through another seed's autoencoder, and
rows trained side by side in worker processes."""
import operator

import jax
import numpy as np

from experiments.common import run_jobs
from jsoft.models import pca as pca_lib
from jsoft.models import soft_ae
from jsoft.transfer import recode


def test_recode_between_nested_pca_autoencoders_keeps_the_leading_codes():
    # Untrained autoencoders are exactly their PCA (soft_ae.init), and PCA codes are nested: the codes of a
    # 4-component model of the same basis are the first 4 codes of the 8-component one.
    rng = np.random.default_rng(0)
    data = (rng.normal(size=(64, 30, 3)) * np.linspace(2.0, 0.1, 90).reshape(30, 3)).astype(np.float32)
    pca = pca_lib.fit(data.reshape(64, -1), 16, method="svd")
    big = soft_ae.init(jax.random.key(1), soft_ae.SoftAEConfig(latent=8, pca_dim=16, hidden=8, units=1), pca)
    small = soft_ae.init(jax.random.key(2), soft_ae.SoftAEConfig(latent=4, pca_dim=16, hidden=8, units=1), pca)
    z = np.asarray(soft_ae.encode(big, data[:10]))
    out = recode([{"name": "s", "z": z}], big, small)
    np.testing.assert_allclose(out[0]["z"], z[:, :4], atol=1e-4)
    assert out[0]["name"] == "s"


def test_run_jobs_in_workers_gives_the_sequential_results_in_order():
    jobs = [3, -1, 7, 0, -5]
    assert run_jobs(operator.neg, jobs, 2) == [-3, 1, -7, 0, 5] == run_jobs(operator.neg, jobs, 1)
