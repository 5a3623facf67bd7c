#!/usr/bin/env bash
# Build acados v0.5.1 from source, offline, for benchmarks/frey.py (Frey et al. Table 1).
#
# acados is NOT a dependency of torch_mpcrl: this script only serves the benchmark.
#
# What it does (each step is skipped when its output is already there, so it is idempotent):
#   1. checks out acados v0.5.1 from a local bare mirror into $ACADOS_BUILD_ROOT/acados
#      (clone of $MIRROR/acados+acados/repo) and places blasfeo and hpipm at the submodule
#      paths external/blasfeo, external/hpipm at the commits v0.5.1 pins
#      (`git ls-tree v0.5.1 external/`); the other submodules are not needed for HPIPM;
#   2. cmake -DACADOS_WITH_OPENMP=OFF, make -j$JOBS install (into acados/lib, acados/include);
#   3. builds the tera_renderer Rust crate (tag v0.2.0, the TERA_VERSION acados_template 0.5.1
#      asks for) with cargo, offline, against Debian's packaged crates in /usr/share/cargo/registry
#      (apt packages librust-tera-dev, librust-clap-dev, librust-serde-json-dev, installed if
#      missing) through cargo source replacement; Debian ships tera 1.17 and clap 4.0, so the
#      crate's version requirements (tera 1.19, clap 4.4.11) are relaxed in the build copy;
#      the binary goes to acados/bin/t_renderer;
#   4. pip installs interfaces/acados_template into the bench venv ($BENCH_VENV).
#
# Mirrors: bare git dirs as the `fetch` tool leaves them (github:acados/acados, github:giaf/blasfeo,
# github:giaf/hpipm, github:acados/tera_renderer) under $MIRROR/owner+name/repo.
#
# Usage:
#   bash benchmarks/acados/build.sh            # build (or check) everything
#   source /work/acados_build/env.sh           # written by this script: exports the variables below
#   python benchmarks/frey.py
#
# Environment (defaults in brackets):
#   ACADOS_BUILD_ROOT [/work/acados_build]  where the checkouts and the build go (outside the repo)
#   MIRROR            [/work/.mirror]       the bare mirrors
#   BENCH_VENV        [/work/benchvenv]     the venv that gets acados_template
#   JOBS              [2]                   make -j
# After the build, use acados with
#   export ACADOS_SOURCE_DIR=$ACADOS_BUILD_ROOT/acados
#   export LD_LIBRARY_PATH=$ACADOS_SOURCE_DIR/lib:$LD_LIBRARY_PATH
set -euo pipefail

ACADOS_BUILD_ROOT=${ACADOS_BUILD_ROOT:-/work/acados_build}
MIRROR=${MIRROR:-/work/.mirror}
BENCH_VENV=${BENCH_VENV:-/work/benchvenv}
JOBS=${JOBS:-2}
ACADOS_TAG=v0.5.1
TERA_TAG=v0.2.0
CARGO=${CARGO:-$(command -v cargo || echo "$HOME/.cargo/bin/cargo")}

SRC=$ACADOS_BUILD_ROOT/acados
log() { printf '[acados build %s] %s\n' "$(date -u +%H:%M:%S)" "$*"; }

mkdir -p "$ACADOS_BUILD_ROOT"

# 1. sources ---------------------------------------------------------------------------------
if [ ! -d "$SRC/.git" ]; then
    log "cloning acados $ACADOS_TAG from $MIRROR/acados+acados/repo"
    git clone --quiet --no-checkout "$MIRROR/acados+acados/repo" "$SRC"
    git -C "$SRC" -c advice.detachedHead=false checkout --quiet "$ACADOS_TAG"
fi
[ "$(git -C "$SRC" rev-parse HEAD)" = "$(git -C "$SRC" rev-parse "$ACADOS_TAG^{commit}")" ] \
    || { echo "$SRC is not at $ACADOS_TAG" >&2; exit 1; }

place_submodule() {  # name mirror
    local path=external/$1 mirror=$MIRROR/$2/repo pin
    pin=$(git -C "$SRC" ls-tree "$ACADOS_TAG" "$path" | awk '{print $3}')
    if [ ! -e "$SRC/$path/.git" ]; then
        log "placing $path at $pin"
        rm -rf "${SRC:?}/$path"
        git clone --quiet --no-checkout "$mirror" "$SRC/$path"
        git -C "$SRC/$path" -c advice.detachedHead=false checkout --quiet "$pin"
    fi
    [ "$(git -C "$SRC/$path" rev-parse HEAD)" = "$pin" ] || { echo "$path is not at $pin" >&2; exit 1; }
}
place_submodule blasfeo giaf+blasfeo
place_submodule hpipm giaf+hpipm

# 2. C library -------------------------------------------------------------------------------
if [ ! -f "$SRC/lib/libacados.so" ]; then
    log "cmake + make -j$JOBS install"
    mkdir -p "$SRC/build"
    (cd "$SRC/build" && cmake .. -DACADOS_WITH_OPENMP=OFF -DACADOS_PYTHON=ON -DCMAKE_BUILD_TYPE=Release >cmake.log 2>&1 \
        || { tail -30 cmake.log; exit 1; })
    (cd "$SRC/build" && make -j"$JOBS" install >make.log 2>&1 || { tail -40 make.log; exit 1; })
fi
log "libacados: $(ls "$SRC"/lib/libacados.so)"

# 3. tera renderer ---------------------------------------------------------------------------
if [ ! -x "$SRC/bin/t_renderer" ]; then
    if [ ! -d /usr/share/cargo/registry/tera-1.17.1 ] || [ ! -d /usr/share/cargo/registry/clap-4.0.32 ]; then
        log "installing Debian's packaged Rust crates"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
            librust-tera-dev librust-clap-dev librust-serde-json-dev >/dev/null
    fi
    TERA=$ACADOS_BUILD_ROOT/tera_renderer
    if [ ! -d "$TERA/.git" ]; then
        git clone --quiet --no-checkout "$MIRROR/acados+tera_renderer/repo" "$TERA"
        git -C "$TERA" -c advice.detachedHead=false checkout --quiet "$TERA_TAG"
    fi
    # Debian's versions: relax the crate's requirements in the build copy only
    sed -i -e 's/^tera = .*/tera = "1.17"/' \
        -e 's/^clap = .*/clap = { version = "4.0", features = ["derive"] }/' "$TERA/Cargo.toml"
    mkdir -p "$TERA/.cargo"
    cat >"$TERA/.cargo/config.toml" <<'EOF'
[source.crates-io]
replace-with = "debian"

[source.debian]
directory = "/usr/share/cargo/registry"

[net]
offline = true
EOF
    log "cargo build --release (offline, Debian crates)"
    (cd "$TERA" && rm -f Cargo.lock && "$CARGO" build --release --offline >cargo.log 2>&1 \
        || { tail -40 cargo.log; exit 1; })
    mkdir -p "$SRC/bin"
    cp "$TERA/target/release/t_renderer" "$SRC/bin/t_renderer"
fi
log "t_renderer: $("$SRC/bin/t_renderer" --version)"

# 4. Python interface ------------------------------------------------------------------------
if ! "$BENCH_VENV/bin/python" -c "import acados_template" 2>/dev/null; then
    log "pip install acados_template into $BENCH_VENV"
    "$BENCH_VENV/bin/pip" install -q -e "$SRC/interfaces/acados_template"
fi

cat >"$ACADOS_BUILD_ROOT/env.sh" <<EOF
export ACADOS_SOURCE_DIR=$SRC
export LD_LIBRARY_PATH=$SRC/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}
EOF
log "done; source $ACADOS_BUILD_ROOT/env.sh before python benchmarks/frey.py"
