#!/usr/bin/env bash
# A private OpenSSH server on 127.0.0.1 for the remote `edge flash` tests (tests/deploy/test_remote_flash.py).
#
#   source .ci/sshd.sh      # in .ci/run, before `make test`: exports the variables below and stops sshd on exit
#   bash .ci/sshd.sh        # standalone: starts it and prints the env file to source (stop: kill $EDGE_TEST_SSHD_PID)
#
# It installs openssh-server and rsync with apt-get when they are missing (as root, or with `sudo -n`),
# makes host and user keys in a fresh temporary directory, and starts sshd as the current user on a free
# high port with its own sshd_config (UsePAM no, StrictModes no, keys only, AuthorizedKeysFile in the temp
# directory), so no system configuration is touched. It then writes and exports
#   EDGE_TEST_SSH_TARGET       user@127.0.0.1
#   EDGE_TEST_SSH_PORT         the port
#   EDGE_TEST_SSH_KEY          the client's private key
#   EDGE_TEST_SSH_KNOWN_HOSTS  a known_hosts file holding the server's host key
#   EDGE_TEST_SSHD_PID         sshd's pid
#   EDGE_TEST_SSH_ENV          the file holding all of the above (the tests read it when the variables are unset)
# Nothing here fails the caller: when sshd cannot be started it says why and the remote tests skip.

_edge_sshd_say() { echo "sshd.sh: $*" >&2; }

_edge_sshd_install() {
    local missing=()
    [[ -x /usr/sbin/sshd ]] || missing+=(openssh-server)
    command -v ssh >/dev/null 2>&1 || missing+=(openssh-client)
    command -v ssh-keygen >/dev/null 2>&1 || missing+=(openssh-client)
    command -v rsync >/dev/null 2>&1 || missing+=(rsync)
    [[ ${#missing[@]} -eq 0 ]] && return 0
    local sudo=()
    if [[ $(id -u) -ne 0 ]]; then
        if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo=(sudo -n); else
            _edge_sshd_say "need ${missing[*]} but cannot install them (not root, no passwordless sudo)"; return 1
        fi
    fi
    command -v apt-get >/dev/null 2>&1 || { _edge_sshd_say "need ${missing[*]}; no apt-get here to install them"; return 1; }
    _edge_sshd_say "installing ${missing[*]} with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    "${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1 \
        || { "${sudo[@]}" apt-get update -qq >/dev/null 2>&1 \
             && "${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1; } \
        || { _edge_sshd_say "apt-get install ${missing[*]} failed"; return 1; }
}

_edge_sshd_start() {
    _edge_sshd_install || return 1
    [[ -x /usr/sbin/sshd ]] || { _edge_sshd_say "no /usr/sbin/sshd"; return 1; }
    local dir user port sftp pid i
    dir=$(mktemp -d "${TMPDIR:-/tmp}/edge-sshd.XXXXXX") || return 1
    chmod 700 "$dir"
    user=$(id -un)
    ssh-keygen -q -t ed25519 -N '' -C edge-test-host -f "$dir/host_ed25519" || return 1
    ssh-keygen -q -t ed25519 -N '' -C edge-test-user -f "$dir/id_ed25519" || return 1
    cp "$dir/id_ed25519.pub" "$dir/authorized_keys" && chmod 600 "$dir/authorized_keys"
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])') || return 1
    sftp=""
    for i in /usr/lib/openssh/sftp-server /usr/libexec/openssh/sftp-server /usr/libexec/sftp-server; do
        [[ -x $i ]] && { sftp=$i; break; }
    done
    cat >"$dir/sshd_config" <<EOF
Port $port
ListenAddress 127.0.0.1
HostKey $dir/host_ed25519
PidFile $dir/sshd.pid
AuthorizedKeysFile $dir/authorized_keys
AllowUsers $user
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
PermitRootLogin prohibit-password
UsePAM no
StrictModes no
PrintMotd no
LogLevel ERROR
${sftp:+Subsystem sftp $sftp}
EOF
    # The privilege-separation directory sshd insists on when it runs as root.
    [[ $(id -u) -eq 0 ]] && mkdir -p /run/sshd && chmod 755 /run/sshd
    /usr/sbin/sshd -f "$dir/sshd_config" -E "$dir/sshd.log" || { _edge_sshd_say "sshd did not start: $(tail -3 "$dir/sshd.log" 2>/dev/null)"; return 1; }
    for i in $(seq 50); do
        [[ -s $dir/sshd.pid ]] && python3 -c "import socket,sys; socket.create_connection(('127.0.0.1', $port), 0.2)" 2>/dev/null && break
        sleep 0.1
    done
    pid=$(cat "$dir/sshd.pid" 2>/dev/null) || { _edge_sshd_say "sshd wrote no pid file: $(tail -3 "$dir/sshd.log")"; return 1; }
    echo "[127.0.0.1]:$port $(cut -d' ' -f1,2 "$dir/host_ed25519.pub")" >"$dir/known_hosts"
    if ! ssh -o BatchMode=yes -o UserKnownHostsFile="$dir/known_hosts" -o StrictHostKeyChecking=yes \
            -o IdentitiesOnly=yes -i "$dir/id_ed25519" -p "$port" "$user@127.0.0.1" true 2>"$dir/client.log"; then
        _edge_sshd_say "sshd runs but a test login failed: $(tail -2 "$dir/client.log") $(tail -2 "$dir/sshd.log")"
        kill "$pid" 2>/dev/null
        return 1
    fi
    cat >"$dir/env" <<EOF
EDGE_TEST_SSH_TARGET=$user@127.0.0.1
EDGE_TEST_SSH_PORT=$port
EDGE_TEST_SSH_KEY=$dir/id_ed25519
EDGE_TEST_SSH_KNOWN_HOSTS=$dir/known_hosts
EDGE_TEST_SSHD_PID=$pid
EDGE_TEST_SSH_ENV=$dir/env
EOF
    set -a
    # shellcheck disable=SC1091
    . "$dir/env"
    set +a
    _edge_sshd_say "sshd for the remote flash tests: $user@127.0.0.1 port $port (pid $pid, files in $dir)"
}

edge_sshd_stop() {
    if [[ -n ${EDGE_TEST_SSHD_PID:-} ]]; then
        kill "$EDGE_TEST_SSHD_PID" 2>/dev/null || true
    fi
    if [[ -n ${EDGE_TEST_SSH_ENV:-} ]]; then
        rm -rf "$(dirname "$EDGE_TEST_SSH_ENV")"
    fi
}

if _edge_sshd_start; then
    if [[ ${BASH_SOURCE[0]} != "$0" ]]; then
        [[ -z $(trap -p EXIT) ]] && trap edge_sshd_stop EXIT
    else
        echo "$EDGE_TEST_SSH_ENV"
    fi
else
    _edge_sshd_say "remote flash tests will be skipped"
fi
true
