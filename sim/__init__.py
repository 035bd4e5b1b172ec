"""The Meta-World reference rollout benchmark: FAST-tokenized autoregressive policy, rollouts, labels."""
