"""The run-time layer shared by builders, export and the closed-loop runner: vocabulary, prompts, the
experience record and memory bank, retrieval, and the scene description D. Imports nothing from builders/."""
