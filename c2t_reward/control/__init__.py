"""Signal controllers of the reward layer: the LLMLight-style LLM controller.

:class:`~c2t_reward.control.llm.LLMController` is a :class:`c2t_env.controllers.Controller`
that ``c2t_env`` finds through the ``c2t.controllers`` entry point (``llm``), without importing
this package; its answers are cached in :class:`~c2t_reward.control.cache.AnswerCache`.
"""
