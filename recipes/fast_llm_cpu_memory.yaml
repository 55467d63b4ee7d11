# workbench train recipes/fast_llm_cpu_memory.yaml data.dataset=data/memory/sft run.output_dir=runs/fast_llm_cpu_memory
# The fast system's LLM on a CPU, trained to read its memories: the model of recipes/fast_llm_cpu.yaml on the
# builder's default few-shot examples (k = 3 memories from other training episodes, at most one per episode, 30 % of
# the prompts without memories, so it decides at k = 0 and k = 3; verified reflection corrections are memories,
# the decisions they correct are not). On a shared machine add run.threads=1.
# Data (overrides: stepwise R, which the from-scratch model copies D's numbers into; the terse layout's one-line
# system prompt):
#   workbench build memory --source native --input runs/collect --out data/memory --fewshot --reflection analytic.reasoning=stepwise fewshot.layout=terse
# Evaluate (the value of memory: k0 and k3 by scene tokens, text, ego, random, at 90 / 900 / all memories):
#   workbench eval llm --model runs/fast_llm_cpu_memory --data data/memory/sft:val --encoder runs/scene_encoder --out eval/fast_memory
# Result (seed 0, 150 held-out queries of 160 simulator episodes): 0.847 on the built prompts, k0 0.813, k3 text
# 0.827, k3 scene tokens 0.793, k3 random 0.747, no parse failures; 69 min on one shared thread; docs/results.md.
recipe: fast_llm
run:
  output_dir: runs/fast_llm_cpu_memory
  seed: 0
  log_every_steps: 10
  checkpoint_every_steps: 100
  keep_checkpoints: 2
  device: cpu
model:
  from_scratch: true
  dtype: float32
  scratch:
    vocab_size: 1024
    hidden_size: 192
    intermediate_size: 512
    num_hidden_layers: 4
    num_attention_heads: 8  # head width 24; cited data: 0.803 / 0.765 (2 seeds) vs 0.730 (4 heads), 0.749 (12)
    num_key_value_heads: 8  # full multi-head: copies D's numbers, 0.87x the step of 4 (GQA repeats k/v); README
    max_position_embeddings: 2048
    tie_word_embeddings: true
lora:
  enabled: false
data:
  dataset: ""
  train_split: train
  eval_split: ""
  max_length: 2048
  balance: sqrt  # rare decisions repeated by the square root of their ratio to the commonest
  balance_max_repeat: 4
optim:
  lr: 0.003
  adam_beta1: 0.9
  adam_beta2: 0.95
  weight_decay: 0.01
  schedule: cosine
  warmup_steps: 20
  global_batch_size: 8
  # 1 (x 8 accumulated): nothing padded (a random batch of 8 is 25 % padding), the loss normalised over the
  # step's answer tokens, so the same curve as a batch of 8 (tested); 0.62x its step side by side
  per_device_batch_size: 1
  epochs: 1.5  # passes over the repeated rows
  max_grad_norm: 1.0
train:
  bf16: false
  gradient_checkpointing: false
  # the LM head on the answer positions only (TRL scores every position off Triton): the same loss, 0.93x the step
  answer_logits_only: true
