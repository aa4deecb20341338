-- Run once by the postgres image on an empty data volume (docker-entrypoint-initdb.d), as POSTGRES_USER.
-- One database per server: MLflow's backend store and Prefect's API database.
CREATE DATABASE mlflow;
CREATE DATABASE prefect;
