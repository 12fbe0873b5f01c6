"""The linear covariance, re-exported: it lives in :mod:`remsa_tune.covariance` (an engine, layer
2), since the margins and the deployment gate use it as well as the robust tuning."""

from ..covariance import (  # noqa: F401
    NZ,
    Y_ROWS,
    expected_performance,
    linearised_hil,
    lyap_doubling,
    noise_current_gain,
    stats_from_matrices,
)
