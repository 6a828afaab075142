#!/usr/bin/env bash
# Build a minimal Debian base image for docker/Dockerfile without any registry: debootstrap a
# rootfs (python3, venv, pip, CA certificates) from this machine's own Debian mirror, put this
# machine's CA bundle inside (so pip trusts whatever the host trusts, e.g. an egress proxy's CA),
# strip caches and docs, and `docker import` it.
#
# Usage: docker/build_base.sh [TAG]          (default TAG: stereo-rcnn-base:local)
# Env:   SUITE   Debian suite (default: the host's VERSION_CODENAME, e.g. bookworm)
#        MIRROR  Debian mirror URL (default: the first one in /etc/apt/sources.list* serving SUITE)
#        EXTRA_CA a PEM file appended to the image's CA bundle (e.g. the host pip's `cert` when it is
#                 not the system bundle)
# Needs root, debootstrap and a running Docker engine.
set -euo pipefail

tag=${1:-stereo-rcnn-base:local}
# shellcheck disable=SC1091
suite=${SUITE:-$(. /etc/os-release && echo "${VERSION_CODENAME:-}")}
[[ -n $suite ]] || { echo "build_base.sh: cannot tell the Debian suite; set SUITE" >&2; exit 2; }

# The mirror that serves "$suite" itself (not -security/-updates), from one-line and deb822 sources.
find_mirror() {
    local files=() f
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; do
        [[ -f $f ]] && files+=("$f")
    done
    ((${#files[@]})) || return 0
    awk -v suite="$suite" '
        # deb822 format: stanzas of Types/URIs/Suites fields separated by blank lines
        function stanza_end() {
            if (!found && types ~ /[[:space:]]deb([[:space:]]|$)/ && index(suites, " " suite " ") && uris ~ /^https?:/) {
                print uris; found = 1
            }
            types = uris = suites = ""
        }
        FNR == 1 { stanza_end() }
        # one-line format: deb [opts] URI SUITE COMPONENTS...
        /^[[:space:]]*deb[[:space:]]/ {
            i = 2; if ($i ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
            if (!found && $(i + 1) == suite && $i ~ /^https?:/) { print $i; found = 1 }
            next
        }
        /^Types:/  { types = $0 }
        /^URIs:/   { uris = $2 }
        /^Suites:/ { suites = " " substr($0, 8) " " }
        /^[[:space:]]*$/ { stanza_end() }
        END { stanza_end() }
    ' "${files[@]}" | head -n 1
}
mirror=${MIRROR:-$(find_mirror)}
mirror=${mirror:-http://deb.debian.org/debian}

command -v debootstrap >/dev/null || { echo "build_base.sh: debootstrap not found (apt-get install -y debootstrap)" >&2; exit 2; }
docker info >/dev/null 2>&1 || { echo "build_base.sh: no Docker engine (is dockerd running?)" >&2; exit 2; }

work=$(mktemp -d /var/tmp/stereo-rcnn-base.XXXXXX)
rootfs=$work/rootfs
cleanup() {
    # debootstrap mounts proc/sys inside the target; never rm -rf through a live mount.
    if [[ -d $rootfs ]]; then
        awk -v root="$rootfs" 'index($2, root) == 1 { print $2 }' /proc/mounts | sort -r |
            while read -r m; do umount -l "$m" || true; done
    fi
    rm -rf --one-file-system "$work"
}
trap cleanup EXIT

echo "build_base.sh: debootstrap $suite from $mirror" >&2
debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
    "$suite" "$rootfs" "$mirror" > "$work/debootstrap.log" 2>&1 ||
    { tail -n 30 "$work/debootstrap.log" >&2; exit 1; }

# The host's CA bundle and its locally added CAs, so that TLS inside the image trusts the same roots.
install -m 0644 /etc/ssl/certs/ca-certificates.crt "$rootfs/etc/ssl/certs/ca-certificates.crt"
if compgen -G "/usr/local/share/ca-certificates/*" >/dev/null; then
    cp -a /usr/local/share/ca-certificates/. "$rootfs/usr/local/share/ca-certificates/"
fi
if [[ -n ${EXTRA_CA:-} ]]; then
    cat "$EXTRA_CA" >> "$rootfs/etc/ssl/certs/ca-certificates.crt"
fi
# pip trusts only its own certifi copy unless told otherwise; point it at that bundle.
printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > "$rootfs/etc/pip.conf"

# Nothing here is needed at run time: package caches and indexes, docs, man pages, translations.
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
    "$rootfs"/usr/share/locale/* "$rootfs"/var/log/*.log "$rootfs"/var/cache/debconf/*-old

tar --numeric-owner -C "$rootfs" -c . |
    docker import --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' \
        --message "debootstrap $suite from $mirror" - "$tag" >/dev/null
echo "build_base.sh: imported $tag ($(docker image inspect --format '{{.Size}}' "$tag") bytes)" >&2
