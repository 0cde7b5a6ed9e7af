"""The slots of a row's scalars as the runner's lane kernel writes them
(:func:`robq_sim.lane_kernel.step`, per loop ``srow[j]``) and the table writer reads them:
the filter step into k (p, q, beta, the membership verdict of x(k): 1.0, 0.0, or -1.0 for
the general path), the control at k (lambda, the bound), the stage cost, and step k's
filter and control ms per loop."""

__all__ = ["ROW_BETA", "ROW_BOUND", "ROW_CMS", "ROW_FMS", "ROW_INSIDE", "ROW_LAMBDA", "ROW_P",
           "ROW_Q", "ROW_SIZE", "ROW_STAGE"]

ROW_P, ROW_Q, ROW_BETA, ROW_INSIDE, ROW_LAMBDA, ROW_BOUND, ROW_STAGE, ROW_FMS, ROW_CMS = range(9)
ROW_SIZE = 9
