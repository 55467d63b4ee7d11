#!/usr/bin/env bash
# Throwaway venvs (never .venv: their pins fight ours) with the two trainers people fine-tune our
# instruction data with, LLaMA-Factory and ms-swift, then eval/check_peer_loaders.py in each: it loads every
# built output given with the tool's OWN dataset loader and preprocessing, with the card's template and
# cutoff_len / max_length, and fails when a row is dropped or an image's tokens are cut.
#
#   bash eval/peer_loaders.sh install                 # both venvs (~6 GB each, mostly the CUDA torch wheels)
#   bash eval/peer_loaders.sh check OUT1 OUT2 ...     # build folders of `workbench build instruct`
#
# Versions: LLaMA-Factory 0.9.5, ms-swift 4.6.0 (../shared/notes/sft-data-format.md), torch 2.14.1 +
# torchvision 0.29.1 (on this machine pip takes them from local disk on Python 3.11).
# The tiny processors the checks need (Qwen2.5-VL, InternVL; random tokenizers, no weights) are built by
# check_peer_loaders.py --make-processors with the workbench's own interpreter.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
lf=${PEER_LLAMAFACTORY_VENV:-/tmp/peer-llamafactory}
sw=${PEER_SWIFT_VENV:-/tmp/peer-swift}
wb_python=${WORKBENCH_PYTHON:-$here/../.venv/bin/python}
procs=${PEER_PROCESSORS:-/tmp/peer-processors}

install_one() {  # venv, package spec
    [ -x "$1/bin/python" ] || python3.11 -m venv "$1"
    "$1/bin/pip" install -q torch==2.14.1 torchvision==0.29.1
    "$1/bin/pip" install -q "$2"
    "$1/bin/python" -c "import importlib.metadata as m; print('$1:', '$2', m.version('transformers'), 'transformers')"
}

case "${1:-}" in
  install)
    install_one "$lf" "llamafactory==0.9.5"
    install_one "$sw" "ms-swift==4.6.0"
    ;;
  check)
    shift
    [ $# -ge 1 ] || { echo "usage: $0 check BUILD_DIR..." >&2; exit 2; }
    "$wb_python" "$here/check_peer_loaders.py" --make-processors "$procs"
    status=0
    "$lf/bin/python" "$here/check_peer_loaders.py" --tool llamafactory --processors "$procs" "$@" || status=1
    "$sw/bin/python" "$here/check_peer_loaders.py" --tool swift --processors "$procs" "$@" || status=1
    exit $status
    ;;
  *)
    echo "usage: $0 install | check BUILD_DIR..." >&2; exit 2 ;;
esac
