# workbench train recipes/fast_llm_cpu.yaml data.dataset=data/memory/sft run.output_dir=runs/fast_llm_cpu
# The fast system's LLM for the CPU demo and the closed-loop runner: a small Qwen2 (4 layers, width 192, full
# multi-head attention, about 1.9 M parameters) trained from scratch with a BPE learnt on the training split's
# text (Qwen's special tokens, ChatML template), full fine-tuning on the memory builder's SFT examples, loss on the answer only.
# Data: the compact prompt layout (fast-v4, the builder's default) with the checklist reasoning at k = 0
# (~445 tokens per example with the answer; k = 3 compact is ~1,000, 2.2x the tokens):
#   build memory ... --fewshot fewshot.k=0 analytic.reasoning=checklist
# Rare decisions repeated (data.balance=sqrt: DC x2, LCL x3, LCR x4, STOP x4), 1.39 epochs over them (~940 steps).
# Held-out decision accuracy on 160 mix episodes (seed 41; majority 0.541, the D-facts classifier 0.968): this
# recipe (8 KV heads), seed 0: 0.863, against 0.831 with the 4 KV heads of before (0.831-0.874 per seed for it and
# its near variants); stepwise R 0.853 / 0.866 (4 KV heads 0.813-0.866); on the terse layout (build memory ...
# fewshot.layout=terse, 0.79x the step time of 4 KV heads on compact, side by side) 0.806 / 0.875. Each seed leaves a different
# threshold of the rule table unlearnt. Terse + stepwise at optim.epochs=1.76 (the same wall time): 0.902 (seed 0,
# against 0.806 at 1.39; one seed so far). Every figure, lever and command: recipes/fast_llm_cpu.md.
# Sized for ~11 minutes on a 2-core machine (run.threads=2, nothing else running: 10.9 min for ~5,400 repeated rows
# of 160 simulator episodes x 1.39 epochs; 17-26 min on a slower shared AMD EPYC VM, over the 15-minute budget);
# on a machine shared with other jobs use run.threads=1.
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
  per_device_batch_size: 8  # 2 (x 4 accumulated): ~10 % faster, equal over 20 steps, its 3 seeds 0.78-0.84
  epochs: 1.39  # passes over the repeated rows: the ~940 steps of 2 epochs over the rows as built
  max_grad_norm: 1.0
train:
  bf16: false
  gradient_checkpointing: false
