# workbench train recipes/fast_llm_cpu.yaml data.dataset=data/memory/sft run.output_dir=runs/fast_llm_cpu
# The fast system's LLM for the CPU demo and the closed-loop runner: a small Qwen2 (4 layers, width 192,
# about 1.8 M parameters) trained from scratch with a BPE learnt on the training split's text (Qwen's special
# tokens, ChatML template), full fine-tuning on the memory builder's SFT examples, loss on the answer only.
# Data: the compact prompt layout (fast-v4, the builder's default) with the checklist reasoning, measured on
# fewshot.k=0 data (~445 tokens per example with the answer; k=3 compact is ~1,000, 2.2x the tokens):
#   build memory ... --fewshot fewshot.k=0 analytic.reasoning=checklist
# Rare decisions repeated (data.balance=sqrt: DC x2, LCL x3, LCR x4, STOP x4), 1.39 epochs over them (~940 steps).
# Held-out decision accuracy on 160 mix episodes (majority 0.541, the D-facts classifier 0.968): this version (R says
# why a too-close slow lead is not overtaken) as written, seed 0: 0.831; run at batch 2 x 4 accumulated: 0.840 / 0.811
# / 0.783; before it 0.849 / 0.860 / 0.863 and 0.845 / 0.874 / 0.869 at batch 8 (mean 0.857 / 0.863; README); without
# balancing (data.balance=none optim.epochs=2) 0.844 / 0.847 / 0.842 on the previous collection, with LCR recall
# 0.03-0.25 instead of 0.47-0.56. Closed loop the balanced model changes lanes more: success 0.70 / 0.90 on seeds 2 /
# 1 (teacher 0.90; unbalanced 0.80 on every seed; README). Misses rules whose verdict compares one of D's numbers with
# a threshold (eval llm's per-rule diagnostics). Batch 4, 3 length-grouped epochs, 5 layers, the quoted or the
# number-free (verdicts) reasoning did not do better (verdicts balanced: 0.745, seed 0), nor the prompt under the loss
# (data.train_on_prompt=true: 0.751, seed 0) or the answer's digits weighing 0.1 (train.digit_loss_weight=0.1: 0.813 /
# 0.759 / 0.829). Copy, then judge (analytic.reasoning=quoted_first): 0.832 / 0.845 / 0.774 (R's numbers in the
# prompt 0.61-0.85 against 0.11, the lead verdict still the first wrong check), closed loop 0.60; twice the
# episodes at the same steps (optim.epochs=0.70): 0.800 / 0.733. The lead check taken apart, each number against
# its threshold (analytic.reasoning=stepwise): 0.866 / 0.827 / 0.813, each seed losing a different threshold
# (crossing / time gap / speed limit); stepwise_quoted 0.855 (seed 0). Length-sorted mega-batches of 8 batches on the
# stepwise data (train.sampling=group_by_length train.group_batches=8: 4 % padding instead of 22 %): 0.829 / 0.712
# (seeds 0 / 1), 0.80x the step time side by side. Full multi-head attention (model.scratch.num_key_value_heads=8)
# copies D's digits (time-gap tenths right 0.99 against 0.14) but scored 0.853 (seed 0; README).
# Sized for ~11 minutes on a 2-core machine (run.threads=2, nothing else running: 10.9 min for ~5,400 repeated rows
# of 160 simulator episodes x 1.39 epochs; 17.8-26.2 min on a slower AMD EPYC Zen 2 VM, over the 15-minute budget);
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
    num_key_value_heads: 4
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
