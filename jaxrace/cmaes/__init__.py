"""CMA-ES in JAX: the pure strategy (:mod:`.strategy`) and its host runner (:mod:`.runner`).

``from jaxrace import cmaes`` gives both: ``cmaes.init/ask/tell/should_stop`` and
``cmaes.generation_step/run_generations`` are pure and jittable; ``cmaes.run`` and
``cmaes.run_batch`` drive them in compiled blocks with callbacks, checkpoints and restarts
(``cmaes.compiled_generations`` is ``run``'s block, for a caller outside it).
"""
from jaxrace.cmaes.strategy import (EIG_MAX, RESTART_REASONS, SIGMA_MAX, STOP_REASONS, CMAParams,
                                    CMAState, StopOptions, ask, batch_ask, batch_init,
                                    batch_should_stop, batch_tell, default_fun_history,
                                    default_params, default_popsize, default_stop, float_dtype,
                                    generation_step, init, run_generations, should_stop,
                                    stop_reason_name, tell, warm_start)
from jaxrace.cmaes.host import compiled_generations
from jaxrace.cmaes.runner import BatchResult, CMAResult, Progress, _block_fn, run, run_batch

__all__ = ["CMAParams", "CMAState", "StopOptions", "Progress", "CMAResult", "BatchResult",
           "default_params", "default_popsize", "default_stop", "default_fun_history", "init",
           "ask", "tell", "should_stop", "stop_reason_name", "batch_init", "batch_ask",
           "batch_tell", "batch_should_stop", "run", "run_batch", "float_dtype",
           "warm_start", "generation_step", "run_generations", "compiled_generations", "STOP_REASONS",
           "RESTART_REASONS", "SIGMA_MAX", "EIG_MAX"]
