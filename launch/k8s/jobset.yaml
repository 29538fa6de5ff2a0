# Kubernetes (GKE) JobSet for a TPU or GPU node pool: one pod per host, one mvlad process per pod.
# Rendered by launch/k8s.sh, which substitutes the ${...} variables and checks them; do not apply it by hand.
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: ${JOB_NAME}
  annotations:
    alpha.jobset.sigs.k8s.io/exclusive-topology: cloud.google.com/gke-nodepool
spec:
  failurePolicy:
    maxRestarts: 3
  replicatedJobs:
    - name: workers
      replicas: 1
      template:
        spec:
          parallelism: ${NUM_HOSTS}
          completions: ${NUM_HOSTS}
          backoffLimit: 0
          template:
            metadata:
              annotations:
                gke-gcsfuse/volumes: "true"  # the GCS FUSE CSI sidecar mounts BUCKET at /gcs/BUCKET
            spec:
              serviceAccountName: ${SERVICE_ACCOUNT}
              restartPolicy: Never
              subdomain: ${JOB_NAME}
              nodeSelector:
                ${NODE_SELECTOR_KEY}: ${NODE_SELECTOR_VALUE}
              containers:
                - name: mvlad
                  image: ${IMAGE}
                  workingDir: /app
                  command: ["bash", "-c"]
                  args:
                    - >-
                      export MVLAD_PROCESS_ID=$JOB_COMPLETION_INDEX;
                      exec mvlad train --config ${CONFIG} --workdir ${WORKDIR} ${EXTRA_ARGS}
                  env:
                    - name: MVLAD_COORDINATOR_ADDRESS
                      value: ${JOB_NAME}-workers-0-0.${JOB_NAME}:8476
                    - name: MVLAD_NUM_PROCESSES
                      value: "${NUM_HOSTS}"
                  ports:
                    - containerPort: 8476
                  volumeMounts:
                    - name: bucket
                      mountPath: /gcs/${BUCKET}
                  resources:
                    limits:
                      ${ACCELERATOR_RESOURCE}: ${ACCELERATORS_PER_HOST}
              volumes:
                - name: bucket
                  csi:
                    driver: gcsfuse.csi.storage.gke.io
                    volumeAttributes:
                      bucketName: ${BUCKET}
                      mountOptions: implicit-dirs
