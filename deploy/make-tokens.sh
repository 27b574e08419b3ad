#!/usr/bin/env bash
# Generates the bearer tokens of a deployment: 32 random bytes each, as hex, from the
# kernel's random source. Nothing is printed but what is asked for.
#
#   deploy/make-tokens.sh env [FILE]   the compose env file (default deploy/fetalfarm.env),
#                                      FETALFARM_WORKER_TOKEN and FETALFARM_CLIENT_TOKEN,
#                                      mode 600; an existing file is left alone
#   deploy/make-tokens.sh k8s          the Kubernetes Secret `fetalfarm-tokens` (keys
#                                      worker-token, client-token) on standard output:
#                                      deploy/make-tokens.sh k8s | kubectl apply -f -
#   deploy/make-tokens.sh file FILE    one token in FILE, mode 600 (for FETALFARM_WORKER_TOKEN_FILE
#                                      or FETALFARM_CLIENT_TOKEN_FILE); an existing file is left
#                                      alone
#   deploy/make-tokens.sh token        one token
#
# Files of tokens must be readable by their owner only: the coordinator and the workers refuse
# a tokens file or a token file that its group or other users may read (`chmod 600 FILE`).
set -euo pipefail

token() {
    od -An -N32 -tx1 /dev/urandom | tr -d ' \n'
}

case "${1:-}" in
env)
    file="${2:-$(dirname "$0")/fetalfarm.env}"
    if [ -e "$file" ]; then
        echo "$file exists: remove it first to make new tokens" >&2
        exit 1
    fi
    (
        umask 077
        {
            echo "# Bearer tokens made by deploy/make-tokens.sh: workers present the first,"
            echo "# clients (fetalfarm submit/watch/results/cancel/delete/jobs) the second."
            echo "FETALFARM_WORKER_TOKEN=$(token)"
            echo "FETALFARM_CLIENT_TOKEN=$(token)"
        } >"$file"
        chmod 600 "$file"
    )
    echo "wrote $file" >&2
    ;;
file)
    file="${2:?usage: $0 file FILE}"
    if [ -e "$file" ]; then
        echo "$file exists: remove it first to make a new token" >&2
        exit 1
    fi
    (
        umask 077
        token >"$file"
        echo >>"$file"
        chmod 600 "$file"
    )
    echo "wrote $file" >&2
    ;;
k8s)
    cat <<YAML
# Bearer tokens made by deploy/make-tokens.sh.
apiVersion: v1
kind: Secret
metadata:
  name: fetalfarm-tokens
  labels:
    app.kubernetes.io/name: fetalfarm
type: Opaque
stringData:
  worker-token: $(token)
  client-token: $(token)
YAML
    ;;
token)
    token
    echo
    ;;
*)
    echo "usage: $0 env [FILE] | k8s | file FILE | token" >&2
    exit 2
    ;;
esac
