"""Training a world model, in the order of the data flow: the run's settings (:mod:`~gwm_gym.training.config`), the
batches each network trains on (:mod:`~gwm_gym.training.batches`), their losses (:mod:`~gwm_gym.training.losses`)
and validations (:mod:`~gwm_gym.training.validation`), the loop every stage shares
(:mod:`~gwm_gym.training.loop`) and the stages themselves (:mod:`~gwm_gym.training.stages`); ``gwm-gym train``
(:mod:`gwm_gym.train`) runs them.
"""
