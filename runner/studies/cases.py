"""The thesis cases (technical notes §4; the ``case`` config group), read by both studies that
run them: ``nhstab reproduce`` and ``nhstab robustness``."""

__all__ = ["CASES", "ADDED_LAW", "ADDED_FIDELITIES", "ORACLE_CASE"]

#: the thesis cases of technical notes §4, in the thesis's order (``case`` config group)
CASES = ("bs_ppr_1", "bs_ppr_2", "bs_ppr_3", "asmc_fl_1", "asmc_fl_2", "asmc_fl_3",
         "asmcbf_fl_1")
#: the added law runs where the thesis's claim is in question (notes §5)
ADDED_LAW = "sigma_process"
ADDED_FIDELITIES = ("chained", "physical")
#: the case whose figure (5.13) needs the non-causal estimator form
ORACLE_CASE = "asmcbf_fl_1"
