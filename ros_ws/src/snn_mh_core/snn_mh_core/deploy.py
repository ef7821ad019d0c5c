"""Deprecated: the old home of snn_mh_core.best_params (best_params.json) and
snn_mh_core.evaluation (`make evaluate`); kept importable until the launcher imports those."""

from snn_mh_core.best_params import (  # noqa: F401
    SIM_STEPS_RANGE,
    BestParamsError,
    DeployedNetwork,
    check_against,
    check_layout,
    check_shape,
    from_layout,
    from_payload,
    load_best_params,
)
from snn_mh_core.evaluation import (  # noqa: F401
    EVALUATION_JSON,
    EVALUATION_PNG,
    EvaluatedEpisode,
    evaluation_report,
    evaluation_seed,
    plot_histogram,
    summary_line,
    write_evaluation,
)
