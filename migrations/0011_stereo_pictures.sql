-- Pictures of stereo localisation datasets (issue 22): the sample they belong to, the camera
-- that took them and what they show.
ALTER TABLE images ADD COLUMN sample_id INTEGER;
ALTER TABLE images ADD COLUMN camera TEXT;
ALTER TABLE images ADD COLUMN kind TEXT;
