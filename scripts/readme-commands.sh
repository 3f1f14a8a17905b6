#!/usr/bin/env bash
# Runs the commands of README.md's ```sh code blocks, as written, in a fresh clone of this repository.
#
#   scripts/readme-commands.sh [--all] [--list]
#
# Each code block runs as one bash script (stopping at its first failing command; a command put in the
# background with `&` is stopped when its block ends) in a clone of the committed tree made with `git clone`,
# so it sees only what a user gets: data/samples/, config/, models/, no ../shared. `cargo run --release --`
# is replaced by an already built binary ($MCL_DLF_BIN, default: target/release/mcl-dlf of this checkout, built
# when missing), so the clone needs no second build.
#
# Blocks that take minutes (a full demo world, training, the test suite itself) are skipped unless --all is
# given; --list prints every block with its verdict and runs nothing. The last line is
# "N passed, N failed, N skipped".
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
all=0
list=0
for a in "$@"; do
    case "$a" in
        --all) all=1 ;;
        --list) list=1 ;;
        *) echo "usage: $0 [--all] [--list]" >&2; exit 2 ;;
    esac
done

# A block is slow when a command in it matches one of these (extended regular expressions).
slow='(-- demo( |$)|cargo test|simulate --world demo|train |recall |--dataset out/(ev|train-world)|out/ev/)'

# Splits README.md into blocks: block_N files holding the commands of the Nth ```sh block.
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
awk -v dir="$work" '
    /^```sh[[:space:]]*$/ { n++; inside = 1; file = sprintf("%s/block_%02d", dir, n); printf "" > file; next }
    /^```/ && inside { inside = 0; close(file); next }
    inside { print >> file }
' "$here/README.md"
blocks=("$work"/block_*)
[ -e "${blocks[0]}" ] || { echo "no \`\`\`sh blocks in README.md" >&2; exit 1; }

if [ "$list" = 0 ]; then
    bin="${MCL_DLF_BIN:-$here/target/release/mcl-dlf}"
    if [ ! -x "$bin" ]; then
        (cd "$here" && cargo build --release --bins)
        bin="$here/target/release/mcl-dlf"
    fi
    clone="$work/clone"
    git clone --quiet --no-hardlinks "$here" "$clone"
    # `cargo run --release -- ARGS` becomes `exec $bin ARGS` (so `$!` of a backgrounded one is the program's
    # pid); any other cargo command goes to cargo.
    real_cargo="$(command -v cargo || echo cargo)"
    mkdir -p "$work/bin"
    {
        echo '#!/usr/bin/env bash'
        echo "if [ \"\$1 \$2 \$3\" = 'run --release --' ]; then shift 3; exec '$bin' \"\$@\"; fi"
        echo "exec '$real_cargo' \"\$@\""
    } > "$work/bin/cargo"
    chmod +x "$work/bin/cargo"
fi

passed=0
failed=0
skipped=0
for b in "${blocks[@]}"; do
    name="README block $((10#${b##*_}))"
    first="$(grep -m1 -v '^[[:space:]]*$' "$b" || true)"
    if [ "$all" = 0 ] && grep -Eq -- "$slow" "$b"; then
        echo "skip ($name, slow): $first"
        skipped=$((skipped + 1))
        continue
    fi
    if [ "$list" = 1 ]; then
        echo "run  ($name): $first"
        continue
    fi
    script="$work/run_${b##*/}.sh"
    {
        echo 'set -eo pipefail'
        echo 'trap '\''jobs -p | xargs -r kill 2>/dev/null || true'\'' EXIT'
        cat "$b"
    } > "$script"
    echo "run  ($name): $first"
    t0=$(date +%s)
    if (cd "$clone" && PATH="$work/bin:$PATH" bash "$script") > "$work/log" 2>&1; then
        echo "  ok in $(( $(date +%s) - t0 )) s"
        passed=$((passed + 1))
    else
        echo "  FAILED after $(( $(date +%s) - t0 )) s; its output:"
        sed 's/^/  | /' "$work/log" | tail -40
        failed=$((failed + 1))
    fi
done
echo "$passed passed, $failed failed, $skipped skipped"
[ "$failed" = 0 ]
