"""Everything drawn: the paper-style figures, the report page, the paper study.  The only
layer (with the notebooks) that imports matplotlib."""

from __future__ import annotations

from .figures import (  # noqa: F401
    AC_COLOR,
    AL_COLOR,
    EFFECT_PANELS,
    KIND_STYLE,
    RAD2DEG,
    RAD2MAS,
    RAD2UAS,
    as_fit_tree,
    card_kind,
    effects_table,
    figure_effects,
    figure_field,
    figure_residuals,
    figure_stability,
    figure_std,
    fit_label,
    model_kind,
    need_groups,
    save_figure,
    use_agg,
)
from .page import (  # noqa: F401
    FIG_CAPTIONS,
    make_report,
    stability_all,
)
from .paper import (  # noqa: F401
    PAPER_CARDS,
    PAPER_OVERRIDES,
    PAPER_SEED,
    QUICK_CARDS,
    QUICK_OVERRIDES,
    RUN_COLUMNS,
    paper_findings,
    record_from_fit,
    run_card,
    run_paper,
)
