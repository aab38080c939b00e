<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-7.602070" y="-154.835554" z="45.878380" active="1" name="chin"/>
 <point x="-28.623994" y="-109.693587" z="40.294500" active="1" name="mouth_left"/>
 <point x="22.080421" y="-111.715727" z="51.614164" active="1" name="mouth_right"/>
 <point x="-6.530303" y="-72.056168" z="66.448718" active="1" name="nose_tip"/>
 <point x="-38.095795" y="-30.921113" z="1.253610" active="1" name="left_eye_left"/>
 <point x="-11.594280" y="-33.250288" z="27.902949" active="1" name="left_eye_right"/>
 <point x="2.661013" y="-29.233500" z="42.561727" active="1" name="nose_bridge"/>
 <point x="24.013838" y="-34.597898" z="36.022064" active="1" name="right_eye_left"/>
 <point x="56.972617" y="-38.543996" z="24.383790" active="1" name="right_eye_right"/>
</PickedPoints>
