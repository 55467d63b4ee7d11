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
# The tiny processors the checks need (Qwen2.5-VL, InternVL: real image processors, a BPE tokenizer fitted to the
# builds' text, no weights) are built in each venv by check_peer_loaders.py --make-processors; logs go to
# $PEER_PROCESSORS/{llamafactory,swift}.log.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
lf=${PEER_LLAMAFACTORY_VENV:-/tmp/peer-llamafactory}
sw=${PEER_SWIFT_VENV:-/tmp/peer-swift}
procs=${PEER_PROCESSORS:-/tmp/peer-processors}

install_one() {  # venv, package spec
    [ -x "$1/bin/python" ] || python3.11 -m venv "$1"
    "$1/bin/pip" install -q torch==2.14.1 torchvision==0.29.1
    "$1/bin/pip" install -q $2
    "$1/bin/python" -c "import importlib.metadata as m; print('$1:', '$2', m.version('transformers'), 'transformers')"
}

case "${1:-}" in
  install)
    install_one "$lf" "llamafactory==0.9.5"
    install_one "$sw" "ms-swift==4.6.0 qwen-vl-utils==0.0.14 timm"  # ms-swift asks for both for Qwen-VL / InternVL
    ;;
  check)
    shift
    [ $# -ge 1 ] || { echo "usage: $0 check BUILD_DIR..." >&2; exit 2; }
    status=0
    for tool in llamafactory swift; do
        venv=$lf; [ $tool = swift ] && venv=$sw
        # Each tool's tiny processors are built with its own transformers, fitted to the builds' text.
        HF_HUB_OFFLINE=1 "$venv/bin/python" "$here/check_peer_loaders.py" --make-processors "$procs/$tool" "$@" >/dev/null
        HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 "$venv/bin/python" "$here/check_peer_loaders.py" --tool $tool \
            --processors "$procs/$tool" "$@" > "$procs/$tool.log" 2>&1 || status=1
        grep -A 20 "^$tool: " "$procs/$tool.log" | grep -E "^$tool: |^   ! " || { tail -20 "$procs/$tool.log"; status=1; }
    done
    exit $status
    ;;
  *)
    echo "usage: $0 install | check BUILD_DIR..." >&2; exit 2 ;;
esac
