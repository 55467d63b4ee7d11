# workbench train recipes/fast_llm_cpu.yaml data.dataset=data/memory/sft run.output_dir=runs/fast_llm_cpu
# Trains the fast system's LLM on a CPU, from scratch: a small Qwen2 (4 layers, width 192, 8 heads with their own
# keys and values) with a BPE learnt on the training text (Qwen's special tokens, ChatML), full fine-tuning, loss on
# the answer only; rare decisions repeated (data.balance=sqrt), 1.76 epochs, micro-batches of one, the LM head on the
# answer positions only. The model the CPU demo and the closed-loop runner drive with. On a shared machine add
# run.threads=1.
# Data (terse layout, stepwise reasoning, k = 0):
#   workbench build memory --source native --input runs/collect --out data/memory --fewshot fewshot.k=0 analytic.reasoning=stepwise fewshot.layout=terse
# Result: held-out decision accuracy 0.891 / 0.846 / 0.891 (seeds 0 / 2 / 3) in about 13 min each on 2 CPU cores; docs/results.md.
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
