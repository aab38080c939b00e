#!/bin/sh
# The last line of a make recipe whose targets depend on option stamps (the Makefile's
# opts_held, written into plan.mk by facecli/plan.py):
#
#   sh scripts/opts-held.sh TARGET 'FILES' 'VARS' TEXT STAMP [TEXT STAMP ...]
#
# Two makes at once on one OUT with different options rewrite each other's stamps
# (OUT/.opts/VAR): TARGET is kept only when, after its command wrote it, every STAMP still holds
# this make's TEXT (a stamp rewritten later is then newer than TARGET, and the next make
# rebuilds it). Else FILES (the outputs of the recipe) are removed and make stops. With VARS
# (a stage that rewrites its outputs every time), TARGET must also exist and be no older than
# the stamps: a command that wrote nothing (--help in an option string) fails as itself,
# not the next stage as missing its input. Every word comes from make: names it checked.
target=$1 files=$2 vars=$3
shift 3
fail() {
    echo "make: $target: $*" >&2
    rm -f $files
    exit 1
}
checks=$#
i=1
while [ "$i" -lt "$checks" ]; do
    eval "text=\${$i} stamp=\${$((i + 1))}"
    printf '%s\n' "$text" | cmp -s - "$stamp" || fail "$stamp changed while it was made (another" \
        "make on this OUT, with other options?): removed; run make again"
    i=$((i + 2))
done
if [ -n "$vars" ]; then
    [ -e "$target" ] || fail "its command wrote nothing (an option such as --help in" \
        "$(echo "$vars" | sed 's/ / or /g')?)"
    n=$#
    while [ "$n" -ge 2 ]; do
        eval "stamp=\${$n}"
        [ "$stamp" -nt "$target" ] && fail "its command did not write it (it is older than" \
            "$stamp; an option such as --help in $(echo "$vars" | sed 's/ / or /g')?)"
        n=$((n - 2))
    done
fi
