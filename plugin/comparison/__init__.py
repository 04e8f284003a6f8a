"""The comparison and the report: image files (:mod:`.images`), the one image comparison
(:mod:`.image_metrics`), differing pixels explained by their rays (:mod:`.agreement`), the
main job (:mod:`.main_job`) and the assembled report (:mod:`.report`)."""
