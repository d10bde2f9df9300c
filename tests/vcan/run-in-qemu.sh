#!/usr/bin/env bash
#
# run-in-qemu.sh: run one command inside a throwaway Linux VM that has a real SocketCAN vcan0.
#
# Usage: tests/vcan/run-in-qemu.sh [OPTIONS] [--] CMD [ARGS...]
#        tests/vcan/run-in-qemu.sh --check
#
# The VM boots Debian's stock kernel (linux-image-amd64) under qemu with TCG (no KVM needed), sees the
# host's root file system read-only over 9p under a tmpfs overlay, and runs CMD in the caller's
# folder with the caller's PATH and HILD_* variables, plus HILD_TEST_VCAN=1 and HILD_VCAN_GUEST=1.
# The caller's folder is shared read-write, so what CMD writes there (pytest cache, reports) lands
# on the host; everything else it writes is discarded at power-off. CMD's stdout goes to our
# stdout, its stderr to our stderr, and its exit code becomes ours.
#
# The guest's /tmp, /run, /dev/shm are its own (empty tmpfs); a caller's folder under /tmp is still
# shared. Only the kernel is downloaded (once, with `apt-get download`, about 70 MB, unpacked into the
# cache folder, never into /): the kernel image and the few modules the VM needs are kept, ~75 MB.
#
# Exit codes: CMD's own; 124 when the VM did not finish within the timeout; 125 when the VM failed
# before it could report an exit code (see its console on stderr); 2 for bad usage or missing tools.

set -euo pipefail

SCRIPT_DIR="$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd -P)"
readonly SCRIPT_DIR
readonly GUEST_INIT="$SCRIPT_DIR/guest-init.sh"

# Modules the guest loads (with their dependencies); can-bcm is optional in case a kernel lacks it.
readonly REQUIRED_MODULES=(virtio_pci 9pnet_virtio 9p overlay can can-raw vcan)
readonly OPTIONAL_MODULES=(can-bcm)

# Bumped whenever the cache layout changes: a cache of another format is rebuilt.
readonly CACHE_FORMAT=1

# Environment passed into the guest besides HILD_* (which always passes): names only.
readonly PASS_ENV=(PATH HOME USER LOGNAME LANG LC_ALL LC_CTYPE LC_MESSAGES TZ CI VIRTUAL_ENV
    PYTHONPATH PYTHONHASHSEED PYTHONDONTWRITEBYTECODE PYTHONWARNINGS PYTEST_ADDOPTS PY_COLORS NO_COLOR)

home_dir=~ # from the password database when HOME is unset
cache_dir="${HILD_VCAN_CACHE:-${XDG_CACHE_HOME:-$home_dir/.cache}/hild-vcan}"
timeout_s="${HILD_VCAN_TIMEOUT:-900}"
memory="${HILD_VCAN_MEMORY:-1G}"
cpus="${HILD_VCAN_CPUS:-1}"
kernel_package="${HILD_VCAN_KERNEL_PACKAGE:-linux-image-amd64}"
share_cwd=1
verbose=0
mode=run
extra_env=()
cleanup_paths=() # temporary folders removed on exit, whatever the exit
cwd=""
run_dir=""

# shellcheck disable=SC2317  # called by the EXIT trap
cleanup() {
    [[ ${#cleanup_paths[@]} -eq 0 ]] || rm -rf -- "${cleanup_paths[@]}"
}
trap cleanup EXIT

usage() {
    cat <<EOF
Usage: ${0##*/} [OPTIONS] [--] CMD [ARGS...]
       ${0##*/} --check

Run CMD inside a qemu VM (real Linux kernel, vcan0 up) in the current folder; exit with its code.

Options:
  --check           report what is missing (tools, cached kernel) and how to install it; then exit
  --cache DIR       kernel cache folder (default \${XDG_CACHE_HOME:-\$HOME/.cache}/hild-vcan;
                    env HILD_VCAN_CACHE); the kernel is downloaded into it once
  --timeout SEC     stop the VM after SEC (> 0) seconds, boot included, exit 124 (default 900;
                    env HILD_VCAN_TIMEOUT)
  --memory SIZE     guest memory, qemu syntax (default 1G; env HILD_VCAN_MEMORY)
  --cpus N          guest CPUs (default 1; env HILD_VCAN_CPUS)
  --env NAME        also pass the variable NAME into the guest (repeatable)
  --no-share-cwd    do not share the current folder read-write: writes to it are discarded
  --verbose         show the kernel's boot messages on stderr
  -h, --help        this text

Environment: HILD_VCAN_KERNEL_PACKAGE names the Debian kernel package (default linux-image-amd64).
EOF
}

die() {
    echo "${0##*/}: $*" >&2
    exit 2
}

log() {
    echo "${0##*/}: $*" >&2
}

# --- Tools -----------------------------------------------------------------------------------

# Each line: command (or file), Debian package providing it.
readonly TOOLS="qemu-system-x86_64 qemu-system-x86
/usr/share/seabios/bios-256k.bin seabios
busybox busybox-static
depmod kmod
modprobe kmod
dpkg-deb dpkg
apt-get apt
apt-cache apt
timeout coreutils
flock util-linux"

# Print the packages whose tool is missing, one per line.
missing_packages() {
    local tool package
    while read -r tool package; do
        if [[ $tool == /* ]]; then
            [[ -e $tool ]] || echo "$package"
        elif ! command -v "$tool" >/dev/null 2>&1 && ! [[ -x /sbin/$tool || -x /usr/sbin/$tool ]]; then
            echo "$package"
        fi
    done <<<"$TOOLS"
    # The initramfs has no C library: busybox must be the statically linked build.
    local bb
    bb="$(command -v busybox 2>/dev/null || true)"
    if [[ -n $bb ]] && ldd "$bb" >/dev/null 2>&1; then
        echo "busybox-static"
    fi
}

# depmod/modprobe live in /sbin, which an unprivileged PATH may lack.
find_tool() {
    local tool=$1
    command -v "$tool" 2>/dev/null || { [[ -x /sbin/$tool ]] && echo "/sbin/$tool"; } \
        || { [[ -x /usr/sbin/$tool ]] && echo "/usr/sbin/$tool"; } || die "missing tool: $tool"
}

check() {
    local missing status=0
    missing="$(missing_packages | sort -u | tr '\n' ' ')"
    if [[ -n ${missing// /} ]]; then
        echo "missing: ${missing% }"
        echo "install with: apt-get install -y --no-install-recommends ${missing% }"
        status=1
    else
        echo "tools: all present ($(qemu-system-x86_64 --version | head -n 1))"
    fi
    if ! command -v xz >/dev/null 2>&1; then
        echo "optional: xz-utils (extracts vmlinux when the kernel is first cached: each boot ~2.5 s faster)"
    fi
    if kernel_cached; then
        echo "kernel: cached in $cache_dir/kernel ($(tail -n 1 "$cache_dir/kernel/ready"))"
    else
        local package
        package="$(resolve_kernel_package)"
        echo "kernel: not cached yet; the first run downloads $package into $cache_dir (about 70 MB,"
        echo "        75 MB kept)"
        if ! apt-cache show "$package" >/dev/null 2>&1; then
            echo "missing: the apt lists do not know $package; run: apt-get update"
            status=1
        fi
    fi
    if [[ -e /dev/kvm ]]; then
        echo "note: /dev/kvm exists but is not used; the VM runs under TCG"
    fi
    return "$status"
}

# --- Kernel cache ----------------------------------------------------------------------------

# The real image package behind a metapackage such as linux-image-amd64 (or the name itself).
resolve_kernel_package() {
    local target
    target="$(apt-cache depends --important "$kernel_package" 2>/dev/null \
        | awk '$1 == "Depends:" && $2 ~ /^linux-image-/ { print $2; exit }' || true)"
    echo "${target:-$kernel_package}"
}

kernel_cached() {
    [[ -f $cache_dir/kernel/ready && $(head -n 1 "$cache_dir/kernel/ready") == "format $CACHE_FORMAT" ]]
}

# Decompress the ELF kernel out of a bzImage (what the kernel's extract-vmlinux does). qemu boots it
# through its PVH entry point, which skips the in-guest decompression: about 2.5 s under TCG.
extract_vmlinux() {
    local image=$1 target=$2 magic tool offset
    for magic in 'xz:\xfd7zXZ\x00' 'zstd:\x28\xb5\x2f\xfd' 'gzip:\x1f\x8b\x08'; do
        tool=${magic%%:*}
        command -v "$tool" >/dev/null 2>&1 || continue
        offset="$(LC_ALL=C grep -obUaP -m 1 "${magic#*:}" "$image" | head -n 1 | cut -d: -f1)" || continue
        [[ -n $offset ]] || continue
        # Trailing data after the stream makes zstd and gzip complain: judge by the output instead.
        case $tool in
            xz) tail -c +$((offset + 1)) "$image" | xz -dc --single-stream >"$target" 2>/dev/null || true ;;
            *) tail -c +$((offset + 1)) "$image" | "$tool" -dc >"$target" 2>/dev/null || true ;;
        esac
        if [[ $(head -c 4 "$target" | od -An -c | tr -d ' ') == '177ELF' ]] && has_pvh_note "$target"; then
            return 0
        fi
    done
    rm -f -- "$target"
    return 1
}

# True when the ELF kernel has the Xen PVH entry note (type 0x12) qemu needs, or readelf is missing.
has_pvh_note() {
    command -v readelf >/dev/null 2>&1 || return 0
    readelf -n "$1" 2>/dev/null | grep -q 'Xen.*(0x00000012)'
}

# Download the kernel package and keep the kernel plus the module closure, under a lock.
# Layout: $cache_dir/kernel/{vmlinuz, vmlinux (when extractable), lib/modules/KVER/..., modules.load,
# ready}.
ensure_kernel() {
    mkdir -p "$cache_dir"
    exec 9>"$cache_dir/.lock"
    flock 9
    if kernel_cached; then
        exec 9>&-
        return
    fi
    local depmod modprobe package work
    depmod="$(find_tool depmod)"
    modprobe="$(find_tool modprobe)"
    package="$(resolve_kernel_package)"
    work="$(mktemp -d "$cache_dir/fetch.XXXXXX")"
    cleanup_paths+=("$work")

    log "downloading $package (once; cached in $cache_dir)"
    local apt_opts=()
    [[ $EUID -eq 0 ]] && apt_opts=(-o APT::Sandbox::User=root)
    (cd "$work" && apt-get "${apt_opts[@]}" download -qq "$package" >&2) \
        || die "apt-get download $package failed (run apt-get update first?)"

    log "unpacking vmlinuz and modules"
    mkdir "$work/x"
    dpkg-deb --fsys-tarfile "$work"/*.deb | tar -x -C "$work/x" --wildcards './boot/vmlinuz-*' './lib/modules/*'
    local kver
    kver="$(basename "$(find "$work/x/lib/modules" -mindepth 1 -maxdepth 1 -type d | head -n 1)")"
    [[ -n $kver ]] || die "no lib/modules in $package"
    # Decompress modules (.ko.xz/.ko.zst/.ko.gz) so the guest's insmod needs no decompressor.
    find "$work/x/lib/modules/$kver" -name '*.ko.xz' -exec xz -d {} +
    find "$work/x/lib/modules/$kver" -name '*.ko.zst' -exec zstd -q -d --rm {} +
    find "$work/x/lib/modules/$kver" -name '*.ko.gz' -exec gzip -d {} +
    "$depmod" -b "$work/x" "$kver"

    # Resolve the load order: modprobe prints "insmod /path" for each module and its dependencies.
    local module order=() line path
    for module in "${REQUIRED_MODULES[@]}" "${OPTIONAL_MODULES[@]}"; do
        if ! line="$("$modprobe" -d "$work/x" -S "$kver" --show-depends "$module" 2>/dev/null)"; then
            if [[ " ${REQUIRED_MODULES[*]} " == *" $module "* ]]; then
                die "kernel $kver has no module $module"
            fi
            log "kernel $kver has no module $module (optional, skipped)"
            continue
        fi
        while read -r _ path _; do
            [[ $path == "$work/x/lib/modules/$kver/"* ]] || continue # "builtin NAME" lines
            path="${path#"$work/x/lib/modules/"}"
            [[ " ${order[*]} " == *" $path "* ]] || order+=("$path")
        done <<<"$line"
    done

    local out="$work/kernel"
    mkdir -p "$out/lib/modules/$kver"
    cp "$work/x/boot/vmlinuz-$kver" "$out/vmlinuz"
    extract_vmlinux "$out/vmlinuz" "$out/vmlinux" || log "no PVH-bootable vmlinux in $package; booting vmlinuz"
    cp "$work/x/lib/modules/$kver"/modules.{order,builtin,builtin.modinfo} "$out/lib/modules/$kver/" 2>/dev/null || true
    for path in "${order[@]}"; do
        mkdir -p "$out/lib/modules/$(dirname "$path")"
        cp "$work/x/lib/modules/$path" "$out/lib/modules/$path"
    done
    "$depmod" -b "$out" "$kver"
    printf '%s\n' "${order[@]}" >"$out/modules.load"
    printf 'format %s\n%s %s\n' "$CACHE_FORMAT" "$package" "$kver" >"$out/ready"

    rm -rf -- "$cache_dir/kernel"
    mv "$out" "$cache_dir/kernel"
    rm -rf -- "$work"
    log "kernel $kver ready ($(du -sh "$cache_dir/kernel" | cut -f1))"
    exec 9>&-
}

# --- One run ---------------------------------------------------------------------------------

# A value inside a qemu option string: commas are doubled.
qemu_escape() {
    printf '%s' "${1//,/,,}"
}

# Quote a value for POSIX sh (guest.conf is read by busybox sh).
sh_quote() {
    printf "'%s'" "${1//\'/\'\\\'\'}"
}

# Build the initramfs: static busybox (the init installs its applets), the init script, the modules.
build_initramfs() {
    local root="$run_dir/initramfs" bb
    bb="$(command -v busybox)"
    mkdir -p "$root"/{bin,sbin,etc,proc,sys,dev,lower,ovl,newroot}
    cp "$bb" "$root/bin/busybox"
    ln -s busybox "$root/bin/sh"
    ln -s ../bin/busybox "$root/sbin/modprobe" # kernel module requests from the guest kernel
    cp "$GUEST_INIT" "$root/init"
    chmod 0755 "$root/init"
    cp -r "$cache_dir/kernel/lib" "$root/lib"
    cp "$cache_dir/kernel/modules.load" "$root/etc/modules.load"
    (cd "$root" && find . | "$bb" cpio -o -H newc 2>/dev/null) >"$run_dir/initramfs.cpio"
}

# Write guest.conf (read by the guest init) and job.sh (run with bash inside the guest's root).
write_job() {
    local ctl="$run_dir/ctl" name
    mkdir -p "$ctl"
    {
        echo "CWD=$(sh_quote "$cwd")"
        echo "SHARE_CWD=$share_cwd"
        echo "VERBOSE=$verbose"
    } >"$ctl/guest.conf"

    {
        echo "# generated by run-in-qemu.sh"
        # Only what is passed below: a clean environment, like a fresh login.
        echo "while read -r name; do unset \"\$name\"; done < <(compgen -e)"
        for name in "${PASS_ENV[@]}" "${extra_env[@]}" $(compgen -e | grep '^HILD_' || true); do
            [[ -v $name ]] && printf 'export %s=%q\n' "$name" "${!name}"
        done
        echo "export HILD_TEST_VCAN=1 HILD_VCAN_GUEST=1"
        # Colours only when our stdout is a terminal, as a program on the host would decide.
        if [[ -t 1 ]]; then
            printf 'export TERM=%q\n' "${TERM:-xterm}"
            printf 'export COLUMNS=%q LINES=%q\n' "$(tput cols 2>/dev/null || echo 80)" "$(tput lines 2>/dev/null || echo 24)"
        else
            echo "export TERM=dumb"
        fi
        printf 'export PWD=%q\n' "$cwd"
        printf 'cd -- %q || { echo "run-in-qemu.sh: %q is not there in the VM" >&2; exit 126; }\n' "$cwd" "$cwd"
        printf 'exec'
        printf ' %q' "$@"
        printf '\n'
    } >"$ctl/job.sh"
}

run_vm() {
    local console_level=quiet
    [[ $verbose -eq 1 ]] && console_level="loglevel=7"
    local kernel="$cache_dir/kernel/vmlinuz"
    [[ -f $cache_dir/kernel/vmlinux ]] && kernel="$cache_dir/kernel/vmlinux"
    local qemu=(
        qemu-system-x86_64 -nodefaults -no-reboot -display none
        -machine q35 -accel tcg -cpu max -smp "$cpus" -m "$memory"
        -kernel "$kernel" -initrd "$run_dir/initramfs.cpio"
        -append "console=ttyS0 $console_level panic=-1 rdinit=/init"
        # ttyS0: kernel console and the job's stderr; ttyS1: the job's stdout.
        -chardev "file,id=ser0,path=$(qemu_escape "$run_dir/stderr.fifo")" -serial chardev:ser0
        -chardev "file,id=ser1,path=$(qemu_escape "$run_dir/stdout.fifo")" -serial chardev:ser1
        # Host root read-only; control folder and (unless --no-share-cwd) the caller's folder writable.
        -virtfs "local,path=/,mount_tag=hildroot,security_model=none,readonly=on,multidevs=remap"
        -virtfs "local,path=$(qemu_escape "$run_dir/ctl"),mount_tag=hildctl,security_model=none"
    )
    if [[ $share_cwd -eq 1 ]]; then
        qemu+=(-virtfs "local,path=$(qemu_escape "$cwd"),mount_tag=hildcwd,security_model=none,multidevs=remap")
    fi
    # The serial lines reach our stdout and stderr through cat, which writes to the descriptors we
    # inherited: had qemu reopened /dev/stdout, a caller writing to a file would later write over
    # the guest's output (each open has its own offset). We hold both FIFOs open read-write (fds 7
    # and 8) so that no open blocks, even if qemu fails to start; closing them ends the cats.
    mkfifo "$run_dir/stdout.fifo" "$run_dir/stderr.fifo"
    exec 7<>"$run_dir/stdout.fifo" 8<>"$run_dir/stderr.fifo"
    cat "$run_dir/stdout.fifo" 7>&- 8>&- &
    local out_pid=$!
    cat "$run_dir/stderr.fifo" >&2 7>&- 8>&- &
    local err_pid=$!
    local status=0
    timeout --foreground --kill-after=10 "$timeout_s" "${qemu[@]}" 7>&- 8>&- </dev/null || status=$?
    exec 7>&- 8>&-
    wait "$out_pid" "$err_pid" || true
    if [[ -f $run_dir/ctl/rc ]]; then
        return "$(cat "$run_dir/ctl/rc")"
    fi
    if [[ $status -eq 124 || $status -eq 137 ]]; then
        log "timeout: the VM did not finish within ${timeout_s} s (--timeout)"
        return 124
    fi
    if [[ $status -gt 128 ]]; then
        log "qemu ended by signal $((status - 128))"
        return "$status"
    fi
    log "the VM stopped without an exit code (qemu status $status); see its console above (--verbose: all of it)"
    return 125
}

main() {
    while [[ $# -gt 0 ]]; do
        case $1 in
            --check) mode=check ;;
            --cache) cache_dir=${2:?--cache needs a folder}; shift ;;
            --timeout) timeout_s=${2:?--timeout needs seconds}; shift ;;
            --memory) memory=${2:?--memory needs a size}; shift ;;
            --cpus) cpus=${2:?--cpus needs a number}; shift ;;
            --env) extra_env+=("${2:?--env needs a variable name}"); shift ;;
            --no-share-cwd) share_cwd=0 ;;
            --verbose) verbose=1 ;;
            -h | --help) usage; exit 0 ;;
            --) shift; break ;;
            -*) die "unknown option $1 (see --help)" ;;
            *) break ;;
        esac
        shift
    done

    if [[ $mode == check ]]; then
        check
        exit
    fi
    [[ $# -gt 0 ]] || { usage >&2; exit 2; }
    [[ $timeout_s =~ ^[1-9][0-9]*$ ]] || die "--timeout must be whole seconds > 0, not '$timeout_s'"
    [[ $cpus =~ ^[1-9][0-9]*$ ]] || die "--cpus must be a positive number, not '$cpus'"
    local missing
    missing="$(missing_packages | sort -u | tr '\n' ' ')"
    [[ -z ${missing// /} ]] || die "missing packages: ${missing% } (apt-get install -y --no-install-recommends ${missing% })"

    cwd="$(pwd -P)"
    [[ $cwd != / ]] || share_cwd=0 # the root is already there, read-only
    ensure_kernel
    run_dir="$(mktemp -d "${TMPDIR:-/tmp}/hild-vcan.XXXXXX")"
    cleanup_paths+=("$run_dir")
    build_initramfs
    write_job "$@"
    local rc=0
    run_vm || rc=$?
    exit "$rc"
}

main "$@"
