"""The run-time layer shared by builders, export and the closed-loop runner: vocabulary, prompts, the
experience record and memory bank, retrieval, the scene description D, the scene facts and the slow system's
rule table. Imports nothing from builders/."""
