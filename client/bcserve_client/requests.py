wrote /work/main/client/bcserve_client/requests.py
