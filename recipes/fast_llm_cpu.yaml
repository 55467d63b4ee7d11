# workbench train recipes/fast_llm_cpu.yaml data.dataset=data/memory/sft run.output_dir=runs/fast_llm_cpu
# The fast system's LLM for the CPU demo and the closed-loop runner: a small Qwen2 (4 layers, width 192, full
# multi-head attention, about 1.9 M parameters) trained from scratch with a BPE learnt on the training split's
# text (Qwen's special tokens, ChatML template), full fine-tuning on the memory builder's SFT examples, loss on the answer only.
# Data: the terse prompt layout (fast-v4-terse: the compact prompt with a one-line system turn) with the stepwise
# reasoning at k = 0 (~395 tokens per example with the answer):
#   build memory ... --fewshot fewshot.k=0 analytic.reasoning=stepwise fewshot.layout=terse
# Rare decisions repeated (data.balance=sqrt: DC x2, LCL x3, LCR x4, STOP x4), 1.76 epochs over them (~1,190 steps),
# in micro-batches of one example (no padding; the same examples and loss per step as a batch of 8), the LM head
# on the answer positions only (train.answer_logits_only; the same loss).
# Held-out decision accuracy on 160 mix episodes (seed 41; majority 0.541, the D-facts classifier 0.968; goals
# 0.841 and 0.871): seeds 0 / 2 / 3: 0.891 / 0.846 / 0.891 (mean 0.876); in padded batches of 8 (the same
# training) seeds 0 / 1 0.902 / 0.889; 1.5 epochs, seeds 0 / 2 / 3: 0.899 / 0.830 / 0.863 (mean 0.864).
# Every figure, lever and command: recipes/fast_llm_cpu.md.
# Training time, 2 threads on a shared 2-core AMD EPYC VM whose speed drifts by a fifth: 13.2 / 13.6 / 13.4 min
# (seeds 0 / 2 / 3, train_runtime, nothing else running), against ~25 min in padded batches of 8. On a machine
# shared with other jobs use run.threads=1.
recipe: fast_llm
run:
  output_dir: runs/fast_llm_cpu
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
  balance: sqrt  # DC x2, LCL x3, LCR x4, STOP x4 on the mix collection (3,756 rows -> 5,415)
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
  epochs: 1.76  # passes over the repeated rows: ~1,190 steps
  max_grad_norm: 1.0
train:
  bf16: false
  gradient_checkpointing: false
  # the LM head on the answer positions only (TRL scores every position off Triton): the same loss, 0.93x the step
  answer_logits_only: true
