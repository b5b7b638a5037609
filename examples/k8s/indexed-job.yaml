# Run the units of one pipeline job on Kubernetes as an Indexed Job.
#
# 1. On a machine that mounts the same volume, plan the job without running it:
#      pipeline ingest --config /data/ingest.toml --out /data/out \
#        --executor external --slurm-units-per-task 4
#    It writes /data/out/_jobs/stats/workers/plan.json and prints the task
#    count N ("... planned as N worker tasks ...").
# 2. Set `completions` below to N and the job folder in `--job-dir`, then
#      kubectl apply -f examples/k8s/indexed-job.yaml
#    Each pod runs `pipeline jobs worker`, which reads its task index from
#    JOB_COMPLETION_INDEX, re-runs the planning command with that task's
#    units and writes their done/failed markers into the job folder.
# 3. When the Indexed Job has finished, run the command of step 1 again: it
#    commits the job (a unit whose pod recorded nothing counts as failed) and
#    plans the next job of the command (for ingest: the chunk pass, in
#    /data/out/_jobs/chunks), which you run the same way.
#
# The job folder, the inputs and the outputs must be on a volume every pod
# mounts at the same path as the planning machine (ReadWriteMany), and the
# image must contain the same `pipeline` build at the path the plan records
# (`command.exe` in plan.json).
apiVersion: batch/v1
kind: Job
metadata:
  name: pipeline-ingest-stats
spec:
  completionMode: Indexed
  completions: 3          # = the task count the planning command printed
  parallelism: 3          # pods at once
  backoffLimitPerIndex: 2 # retry a crashed task; finished units are skipped
  maxFailedIndexes: 10
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: worker
          image: registry.example.com/vla-pipeline:0.1.0
          command: ["/usr/local/bin/pipeline"]
          args: ["jobs", "worker", "--job-dir", "/data/out/_jobs/stats"]
          env:
            - name: RUST_LOG
              value: info
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: pipeline-data
