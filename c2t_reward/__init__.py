"""C2T reward layer, one sub-package per stage of the paper.

=============  =================================================================================
stage          modules
=============  =================================================================================
contract       :mod:`~c2t_reward.records`: the record protocol every stage reads (any env)
1  observe     :mod:`~c2t_reward.observe.captions` (records -> captions),
               :mod:`~c2t_reward.observe.buffer` (the observation buffer D_obs),
               :mod:`~c2t_reward.observe.collect` (records at the env's decision points)
2a prefer      :mod:`~c2t_reward.prefer.pairs` (the pairing distribution),
               :mod:`~c2t_reward.prefer.prompts`, :mod:`~c2t_reward.prefer.judges` (rubric,
               llama.cpp, OpenAI-compatible), :mod:`~c2t_reward.prefer.labels` (SQLite store,
               label sets), :mod:`~c2t_reward.prefer.verdicts` (both-orders decisiveness)
2b distil      :mod:`~c2t_reward.distil.preferences` (label set -> fit),
               :mod:`~c2t_reward.distil.scorer` (Bradley-Terry r_phi, the one dispatcher),
               :mod:`~c2t_reward.distil.fastscore` (compiled inference),
               :mod:`~c2t_reward.distil.tokenizer`
3  shape       :mod:`~c2t_reward.shape.wrapper` (safety mask, mix, C2TReward, RewardMix),
               :mod:`~c2t_reward.shape.normalize`, :mod:`~c2t_reward.shape.schedules`,
               :mod:`~c2t_reward.shape.adapters` (sumo-rl), :mod:`~c2t_reward.shape.fusion`
               (fused scorers), :mod:`~c2t_reward.shape.mask_rate` (mask activation over time)
control        :mod:`~c2t_reward.control.llm` (the LLMLight-style LLM controller,
               ``controller=llm``), :mod:`~c2t_reward.control.cache` (its SQLite answer cache)
commands       :mod:`~c2t_reward.cli.reward` (collect, label), :mod:`~c2t_reward.cli.scorer`
               (fit-scorer, eval-scorer)
=============  =================================================================================
"""
