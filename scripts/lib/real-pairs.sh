# Sourced by the real-imagery training scripts (train-real.sh, train-mixed.sh). The data root
# SRC holds WorldView-3 pairs (US3D layout, SRC/us3d-unlabelled) and GaoFen-7 pairs (WHU-Stereo
# layout, SRC/whu-gf7-unlabelled/left and right).

# prepare_real_training SRC: a one-line error and exit status 2 when a data folder is missing
# (before any set-up work), then the onnxruntime library and the release build the training
# scripts run.
prepare_real_training() {
    local d
    for d in "$1/us3d-unlabelled" "$1/whu-gf7-unlabelled/left" "$1/whu-gf7-unlabelled/right"; do
        [ -d "$d" ] || { echo "$(basename "$0" .sh): missing data folder $d" >&2; exit 2; }
    done
    bash scripts/setup-ort.sh
    cargo build --release --locked -p cbem -p cbem-runner
}

# link_real_pairs SRC DIR...: links every pair of SRC into each folder-layout DIR (left/,
# right/), never copying the imagery. The three held-out pairs (one Jacksonville, one Omaha, one
# GaoFen-7) get a "zval-" prefix so that they sort last, where the trainer takes its validation
# pairs.
link_real_pairs() {
    local us3d="$1/us3d-unlabelled" whu="$1/whu-gf7-unlabelled" l b f
    shift
    for l in "$us3d"/*_LEFT_RGB.tif; do
        b="$(basename "$l" _LEFT_RGB.tif)"
        _link_real_pair "wv3-$b" "$l" "$us3d/${b}_RIGHT_RGB.tif" "$@"
    done
    for l in "$whu"/left/*_left_*.tiff; do
        f="$(basename "$l" .tiff)"
        b="${f/_left_/_}"
        _link_real_pair "gf7-$b" "$l" "$whu/right/${f/_left_/_right_}.tiff" "$@"
    done
}

_link_real_pair() { # name left right DIR...
    local n="$1" dir
    case " JAX_068_022_009 OMA212_039_037 KM_251 " in *" ${n#*-} "*) n="zval-$n" ;; esac
    for dir in "${@:4}"; do
        mkdir -p "$dir/left" "$dir/right"
        ln -sfn "$2" "$dir/left/$n.tif"
        ln -sfn "$3" "$dir/right/$n.tif"
    done
}
