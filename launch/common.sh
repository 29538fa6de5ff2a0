# Shared helpers for the launch scripts (sourced, not run).
die() { echo "$(basename "$0"): error: $*" >&2; exit 2; }
need_var() { for v in "$@"; do [ -n "${!v:-}" ] || die "set $v (see launch/README.md)"; done; }
need_cmd() { for c in "$@"; do command -v "$c" >/dev/null 2>&1 || die "'$c' is not on PATH"; done; }
# CONFIG is FILE or FILE.py:VARIANT (configs/llada8b.py:stage2); the file must exist.
need_config() {
  local file="$1"
  case "$file" in *.py:*) file="${file%.py:*}.py" ;; esac
  [ -f "$REPO_DIR/$file" ] || die "config $1 not found under $REPO_DIR (CONFIG is relative to the repository)"
}
REPO_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# A path every host sees: absolute and not a URL (mvlad_jax uses the local file system; mount buckets with gcsfuse).
need_shared_path() {
  case "$2" in
    *://*) die "$1 must be a path mounted on every host, not a URL (got $2; mount the bucket, e.g. gcsfuse)" ;;
    /*) ;;
    *) die "$1 must be an absolute path that every host sees (got $2)" ;;
  esac
}
